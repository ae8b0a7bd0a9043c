"""Executors: who computes the stale stages of one scene run or of many.

A `Job` is one scene config with its overrides, stage selection and pointer variant. An executor
takes a list of jobs and returns one `Row` per (job, stage): cached, ran, failed or skipped (an
input failed), with seconds and the worker that ran it.

- `LocalExecutor` (the default): each job through `Session.run`, in order, in this process —
  exactly today's single-scene behaviour.
- `DaskExecutor`: the stale stages of all jobs become Dask tasks keyed by
  `econsg-<scene>-<stage>-<artifact key>` with their input stages as dependencies, so independent
  branches run at once and a key shared by two jobs (suite rows, or two clients on one scheduler)
  is one task. Dask does the scheduling, the retries of a task that raised (`retries=`), the
  rescheduling of a task whose worker died (`distributed.scheduler.allowed-failures`), resource
  placement (`resources=`, e.g. `GPU: 1` for the splat stages when CUDA is asked for) and carries
  worker log lines back (`log_event` / `subscribe_topic`). A task first looks the key up in the
  store, so a key another run finished in the meantime is reused, not recomputed; the store's
  atomic publish (rename on a folder, create-only marker on s3://) settles a true race.

Results come back through the cache: the client sets the `latest` pointers and writes each
stage's published files to `outputs/<scene>/` from the artifacts, as a cached local run does.
dask/distributed are imported only when the Dask executor is used.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from .graph import Graph
from .progress import ProgressUI, format_table
from .runner import DEFAULT_JOBS, RunError, Session

LOG_TOPIC = "econsg-log"
# Resources a stage asks of a worker when CUDA is configured; a stage module may declare its own
# `RESOURCES = {...}` (always asked for) instead.
GPU_STAGES = {"splat_rgb": {"GPU": 1}, "splat_semantic": {"GPU": 1}}
RETRIES = 2            # Dask re-runs a task that raised an unexpected exception this many times
ALLOWED_FAILURES = 2   # ... and reschedules a task whose worker died this many times, then gives up


class ExecutorError(Exception):
    """The executor cannot start (scheduler unreachable, no worker offers a needed resource)."""


@dataclass
class Job:
    session: Session
    until: str | None = None
    only: str | None = None
    force: Sequence[str] = ()
    variant: str = ""
    label: str = ""  # a suite row's name


@dataclass
class Row:
    scene: str
    stage: str
    action: str  # cached | ran | failed | skipped
    seconds: float
    worker: str
    key: str
    label: str = ""
    error: str = ""


@dataclass
class SuiteResult:
    rows: list[Row] = field(default_factory=list)

    @property
    def failed(self) -> list[Row]:
        return [r for r in self.rows if r.action == "failed"]

    @property
    def ran(self) -> list[Row]:
        return [r for r in self.rows if r.action == "ran"]

    def table(self) -> str:
        labelled = any(r.label for r in self.rows)
        header = ["scene"] + (["row"] if labelled else []) + ["stage", "cached/ran/failed", "seconds", "worker"]
        rows = [[r.scene] + ([r.label or "-"] if labelled else []) + [r.stage, r.action, f"{r.seconds:.2f}", r.worker]
                for r in self.rows]
        return format_table(rows, header)


class LocalExecutor:
    """Each job through `Session.run`, one after another, in this process (up to `jobs` of a
    job's stages at once)."""

    name = "local"

    def __init__(self, jobs: int = DEFAULT_JOBS):
        self.jobs = jobs

    def run(self, jobs: Sequence[Job], ui: ProgressUI, device: str = "auto", wait: bool = True) -> SuiteResult:
        result = SuiteResult()
        for job in jobs:
            s = job.session
            try:
                rr = s.run(until=job.until, only=job.only, force=job.force, variant=job.variant, wait=wait,
                           ui=ui, device=device, jobs=self.jobs)
                done, error = rr.results, ""
            except RunError as exc:
                done, error = getattr(exc, "results", []), str(exc)
            for r in done:
                result.rows.append(Row(s.scene, r.name, r.action, r.seconds, "local", r.key, job.label,
                                       error if r.action == "failed" else ""))
            if error and not any(r.action == "failed" for r in done):
                result.rows.append(Row(s.scene, "-", "failed", 0.0, "local", "", job.label, error))
        return result


# ---- the Dask executor -----------------------------------------------------------------------

def _package(graph: Graph) -> str:
    """The registry module's name: what `Graph.load` takes on a worker."""
    return graph.project.registry.__name__


@dataclass
class TaskSpec:
    """What a worker needs to run one stage of one scene: picklable, no credentials."""

    package: str
    state: dict          # the Session's attributes, less its graph and fingerprint memo
    stage: str
    key: str
    version: int
    code: Any            # the code hash the client keyed the stage with (Planned.code)
    forced: bool
    variant: str
    device: str
    actions: dict        # stage -> cached | ran of this job, known to the client


def _session_state(s: Session) -> dict:
    return {k: v for k, v in vars(s).items() if k not in ("graph", "project", "fingerprints")}


_GRAPHS: dict[str, Graph] = {}
_GRAPHS_LOCK = threading.Lock()


def _worker_session(spec: TaskSpec) -> Session:
    with _GRAPHS_LOCK:
        graph = _GRAPHS.get(spec.package)
        if graph is None:
            graph = _GRAPHS[spec.package] = Graph.load(spec.package)
    s = Session.__new__(Session)
    s.__dict__.update(spec.state)
    s.graph = graph
    s.project = graph.project
    s.fingerprints = None
    s._publish = lambda *a, **k: None  # the client publishes outputs/<scene>/ from the artifact
    return s


def _worker_name() -> str:
    try:
        from distributed import get_worker

        w = get_worker()
        return str(w.name if w.name is not None and not str(w.name).isdigit() else w.address)
    except (ImportError, ValueError):
        return "local"


def _emit(scene: str, stage: str, msg: str) -> None:
    try:
        from distributed import get_worker

        get_worker().log_event(LOG_TOPIC, {"scene": scene, "stage": stage, "msg": msg})
    except (ImportError, ValueError):
        pass


class _WorkerUI:
    """What `_run_stage` needs of a ProgressUI, on a worker: lines go to the client as events."""

    enabled = True

    def __init__(self, scene: str):
        self.scene = scene
        self.stage = ""

    def __enter__(self) -> "_WorkerUI":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def log(self, msg: str) -> None:
        _emit(self.scene, self.stage, msg)

    warn = log

    def factory(self, iterable, total=None, desc: str = "", unit: str = "it", stage: str | None = None):
        start, count = time.perf_counter(), 0
        marks = {max(1, round(total * q)) for q in (0.25, 0.5, 0.75)} if total else set()
        for item in iterable:
            yield item
            count += 1
            if count in marks or count == total:
                el = time.perf_counter() - start
                rate = count / el if el > 0 else float("inf")
                self.log(f"  {stage or self.stage}: {desc or 'progress'} {count}/{total or '?'} ({rate:.1f} {unit}/s)")


def run_stage_task(spec: TaskSpec, *deps: dict) -> dict:
    """One stage on a worker. Returns a result dict; a StageError is a 'failed' result, not an
    exception (Dask would retry it); anything unexpected raises, and Dask retries it."""
    t0 = time.perf_counter()
    scene = spec.state["config"].name
    base = {"scene": scene, "stage": spec.stage, "key": spec.key, "worker": _worker_name()}
    actions = dict(spec.actions)
    for d in deps:
        actions.update(d.get("actions", {}))
    bad = next((d for d in deps if d["action"] in ("failed", "skipped")), None)
    if bad is not None:
        return {**base, "action": "skipped", "seconds": 0.0, "actions": actions,
                "error": f"not run: its input {bad['stage']} failed"}
    s = _worker_session(spec)
    try:
        local = s.graph[spec.stage]
    except Exception as exc:  # GraphError: the worker's stage package lacks the stage
        return {**base, "action": "failed", "seconds": 0.0, "actions": actions,
                "error": f"stage {spec.stage} failed: worker {base['worker']}: {exc}"}
    if local.version != spec.version or s.graph.closure(spec.stage).code != spec.code:
        return {**base, "action": "failed", "seconds": 0.0, "actions": actions,
                "error": f"stage {spec.stage} failed: worker {base['worker']} has other code for it "
                         f"({local.source_path}); install the client's version on every worker"}
    ui = _WorkerUI(scene)
    if not spec.forced and _usable(s, spec.stage, spec.key, ui.warn):  # done by another run meanwhile
        actions[spec.stage] = "cached"
        return {**base, "action": "cached", "seconds": time.perf_counter() - t0, "actions": actions}
    s._active = dict(ui=ui, variant=spec.variant, device=spec.device, threads=None)
    try:
        s._run_stage(spec.stage, s.plan[spec.stage], ui, spec.variant, spec.device, None)
    except RunError as exc:
        return {**base, "action": "failed", "seconds": time.perf_counter() - t0, "actions": actions,
                "error": str(exc)}
    actions[spec.stage] = "ran"
    return {**base, "action": "ran", "seconds": time.perf_counter() - t0, "actions": actions}


def worker_config() -> dict[str, Any]:
    """Dask settings every worker we start gets. CPython 3.11 before 3.11.9 can deadlock when one
    thread calls sys._current_frames() while another runs the garbage collector (python/cpython
    #116969, dask/distributed#8616), and Dask's statistical profiler does that every 10 ms in every
    worker: seen here as a whole test process hung, every thread waiting for the GIL. A task is a
    whole stage, so the profile is of little use; it is off where the interpreter is affected."""
    import sys

    if (3, 11) <= sys.version_info[:3] < (3, 11, 9):
        return {"distributed.worker.profile.enabled": False}
    return {}


def _cuda_count() -> int:
    try:
        import torch

        return torch.cuda.device_count() if torch.cuda.is_available() else 0
    except ImportError:
        return 0


class DaskExecutor:
    """Dask distributed: `scheduler=None` starts a LocalCluster sized to this machine."""

    name = "dask"

    def __init__(self, scheduler: str | None = None, workers: int | None = None,
                 threads_per_worker: int | None = None, processes: bool = True,
                 retries: int = RETRIES, allowed_failures: int = ALLOWED_FAILURES,
                 client: Any = None, log: Callable[[str], None] | None = None):
        self.scheduler = scheduler
        self.workers = workers
        self.threads_per_worker = threads_per_worker
        self.processes = processes
        self.retries = retries
        self.allowed_failures = allowed_failures
        self._client = client
        self._cluster = None
        self._own_client = client is None
        self.log = log or (lambda msg: None)

    # connection ------------------------------------------------------------------------------
    def connect(self) -> Any:
        """The client; a clear ExecutorError naming the scheduler if it cannot be reached."""
        if self._client is not None:
            return self._client
        import dask
        from distributed import Client

        if self.scheduler:
            try:
                self._client = Client(self.scheduler, timeout="10s", set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ExecutorError(f"cannot reach the Dask scheduler at {self.scheduler}: "
                                    f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
            return self._client
        from distributed import LocalCluster

        kwargs: dict[str, Any] = {"processes": self.processes, "dashboard_address": None}
        if self.workers:
            kwargs["n_workers"] = self.workers
        if self.threads_per_worker:
            kwargs["threads_per_worker"] = self.threads_per_worker
        gpus = _cuda_count()
        if gpus:
            kwargs["resources"] = {"GPU": 1}
        with dask.config.set({"distributed.scheduler.allowed-failures": self.allowed_failures, **worker_config()}):
            self._cluster = LocalCluster(**kwargs)
        self._client = Client(self._cluster, set_as_default=False)
        return self._client

    def close(self) -> None:
        if self._cluster is not None and self._client is not None:
            try:  # workers first, so none of them heartbeats to a closed scheduler
                self._client.retire_workers(close_workers=True)
            except Exception:
                pass
        if self._own_client and self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def where(self) -> str:
        return self.scheduler or "a LocalCluster"

    # running ---------------------------------------------------------------------------------
    def _resources(self, s: Session, stage: str, device: str, gpu_workers: bool) -> dict | None:
        declared = getattr(s.graph[stage].module, "RESOURCES", None)
        if declared:
            return dict(declared)
        if stage in GPU_STAGES and (device == "cuda" or (device == "auto" and gpu_workers)):
            return dict(GPU_STAGES[stage])
        return None

    def run(self, jobs: Sequence[Job], ui: ProgressUI, device: str = "auto", wait: bool = True) -> SuiteResult:
        result = SuiteResult()
        # 1. the client plans: cached stages are settled here, stale ones become tasks
        planned: list[tuple[Job, list[tuple[str, str | None]]]] = []  # (stage, dask key | None=cached)
        tasks: dict[str, tuple[Job, str, set[str], dict]] = {}  # dkey -> job, stage, deps, actions
        for job in jobs:
            s = job.session
            selected = s.select(job.until, job.only)
            forced = s.forced(job.force)
            if not is_remote_store(s) and not self.scheduler:
                s.store.clean_stale_temporaries()
            nonce = uuid.uuid4().hex[:8]
            keys: dict[str, str] = {}
            actions: dict[str, str] = {}
            entries: list[tuple[str, str | None]] = []
            for name in selected:
                p = s.plan[name]
                if name not in forced and _usable(s, name, p.key, ui.warn):
                    actions[name] = "cached"
                    entries.append((name, None))
                    continue
                dkey = f"econsg-{s.scene}-{name}-{p.key}" + (f"-forced-{nonce}" if name in forced else "")
                keys[name] = dkey
                deps = {keys[a] for a in s.ancestors(name) if a in keys}
                tasks.setdefault(dkey, (job, name, deps, dict(actions)))
                entries.append((name, dkey))
            planned.append((job, entries))
        client = None
        if tasks or self.scheduler:
            client = self.connect()
        futures: dict[str, Any] = {}
        outcomes: dict[str, dict] = {}
        if tasks:
            workers = client.scheduler_info(n_workers=-1)["workers"] if _accepts_n_workers(client) else client.scheduler_info()["workers"]
            offered: dict[str, float] = {}
            for w in workers.values():
                for r, v in (w.get("resources") or {}).items():
                    offered[r] = max(offered.get(r, 0), v)
            gpu_workers = offered.get("GPU", 0) > 0
            lock_jobs = [] if self.scheduler else [j for j in jobs]
            resources: dict[str, dict | None] = {}
            for dkey, (job, name, deps, actions) in tasks.items():  # every check before any task starts
                s = job.session
                res = resources[dkey] = self._resources(s, name, device, gpu_workers)
                for r, v in (res or {}).items():
                    if offered.get(r, 0) < v:
                        raise ExecutorError(f"stage {name} of scene {s.scene} needs resource {r}={v}, but no "
                                            f"worker of {self.where()} offers it (start one with "
                                            f"`dask worker <scheduler> --resources {r}={v}`, or run with --device cpu)")
            with _scene_locks(lock_jobs, wait, ui.log):
                for dkey, (job, name, deps, actions) in tasks.items():  # insertion order is topological
                    s = job.session
                    res = resources[dkey]
                    spec = TaskSpec(_package(s.graph), _session_state(s), name, s.plan[name].key,
                                    s.graph[name].version, s.plan[name].code, "-forced-" in dkey,
                                    job.variant, device, actions)
                    futures[dkey] = client.submit(run_stage_task, spec, *[futures[d] for d in sorted(deps)],
                                                  key=dkey, retries=self.retries, resources=res, pure=False)
                outcomes = self._gather(client, futures, tasks, ui)
        # 2. results come back through the cache: pointers and published files, on the client
        for job, entries in planned:
            s = job.session
            for name, dkey in entries:
                p = s.plan[name]
                if dkey is None:
                    row = Row(s.scene, name, "cached", 0.0, "-", p.key, job.label)
                else:
                    o = outcomes[dkey]
                    row = Row(s.scene, name, o["action"], float(o.get("seconds", 0.0)), o.get("worker", "-"),
                              p.key, job.label, o.get("error", ""))
                if row.action in ("cached", "ran"):
                    t0 = time.perf_counter()
                    _settle(s, name, p.key, job.variant, ui.warn)
                    if dkey is None:
                        row.seconds = time.perf_counter() - t0
                result.rows.append(row)
        return result

    def _gather(self, client: Any, futures: dict[str, Any], tasks: dict, ui: ProgressUI) -> dict[str, dict]:
        from distributed import as_completed
        from rich.markup import escape

        def on_log(event) -> None:
            _, msg = event
            if isinstance(msg, dict):
                ui.log("  " + escape(f"[{msg.get('scene')}]") + f" {msg.get('msg')}")

        client.subscribe_topic(LOG_TOPIC, on_log)
        outcomes: dict[str, dict] = {}
        total = len(futures)
        try:
            for i, fut in enumerate(as_completed(list(futures.values()), loop=client.loop), 1):
                job, name, _, _ = tasks[fut.key]
                try:
                    o = fut.result()
                except Exception as exc:  # a worker that died too often, or a task that kept raising
                    o = {"scene": job.session.scene, "stage": name, "action": "failed", "seconds": 0.0,
                         "worker": "-", "error": _task_error(exc, name, job.session.scene), "raised": True}
                outcomes[fut.key] = o
                what = o["action"] + (f" in {o['seconds']:.1f} s" if o["action"] == "ran" else "")
                ui.log(f"[{i}/{total}] {o['scene']}/{name}: {what} ({o.get('worker', '-')})")
        except BaseException:
            client.cancel(list(futures.values()))
            raise
        finally:
            try:
                client.unsubscribe_topic(LOG_TOPIC)
            except Exception:
                pass
        for dkey, (_, name, deps, _) in tasks.items():  # Dask errs the dependents of a failed task too
            bad = next((d for d in sorted(deps) if outcomes[d]["action"] in ("failed", "skipped")), None)
            if bad is not None and outcomes[dkey]["action"] == "failed" and outcomes[dkey].get("raised"):
                outcomes[dkey] = {**outcomes[dkey], "action": "skipped",
                                  "error": f"not run: its input {tasks[bad][1]} failed"}
        return outcomes


def _usable(s: Session, name: str, key: str, log) -> bool:
    """The artifact is there and passes the store's cheap integrity check (damaged: set aside)."""
    usable = getattr(s, "_usable", None)
    return usable(name, key, log) if usable else s.store.exists(name, key)


def _settle(s: Session, name: str, key: str, variant: str, log) -> None:
    """Pointer and published files of a finished stage, on the client."""
    cached = getattr(s, "_cached", None)
    if cached is not None:
        cached(name, key, variant, log)
        return
    s.store.set_latest(name, key, variant)
    s._republish(name, key)


def _accepts_n_workers(client: Any) -> bool:
    import inspect

    return "n_workers" in inspect.signature(client.scheduler_info).parameters


def _task_error(exc: BaseException, stage: str, scene: str) -> str:
    from distributed.scheduler import KilledWorker

    if isinstance(exc, KilledWorker):
        return (f"stage {stage} failed: its worker died {ALLOWED_FAILURES + 1} times while running it "
                f"(scene {scene}); see the workers' logs")
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"stage {stage} failed: {type(exc).__name__}: {text}"


def is_remote_store(s: Session) -> bool:
    from .objstore import is_remote

    return is_remote(s.cache)


class _scene_locks:
    """The per-scene locks of all jobs' scenes (sorted, each once) for a run on this machine."""

    def __init__(self, jobs: Sequence[Job], wait: bool, log):
        seen: dict[str, Session] = {}
        for j in jobs:
            seen.setdefault(str(j.session.store.scene_dir), j.session)
        self.sessions = [seen[k] for k in sorted(seen)]
        self.wait, self.log = wait, log
        self._stack = None

    def __enter__(self):
        import contextlib

        self._stack = contextlib.ExitStack()
        for s in self.sessions:
            self._stack.enter_context(s.lock(self.wait, self.log))
        return self

    def __exit__(self, *exc):
        return self._stack.__exit__(*exc)


def make_executor(name: str, scheduler: str | None = None, workers: int | None = None,
                  threads_per_worker: int | None = None, jobs: int = DEFAULT_JOBS) -> LocalExecutor | DaskExecutor:
    if scheduler and name == "local":
        name = "dask"
    if name == "local":
        return LocalExecutor(jobs)
    if name == "dask":
        return DaskExecutor(scheduler=scheduler, workers=workers, threads_per_worker=threads_per_worker)
    raise ExecutorError(f"--executor {name!r}: expected local or dask")


__all__ = ["Job", "Row", "SuiteResult", "LocalExecutor", "DaskExecutor", "ExecutorError", "make_executor",
           "run_stage_task", "worker_config", "GPU_STAGES"]
