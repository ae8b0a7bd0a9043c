"""The runner: keys every stage, runs the stale ones in order, and owns all I/O around them.

A stage runs when no artifact exists under its key (or `--force` names it or an ancestor of it).
Its inputs are opened read-only at their current keys; what it returns is written atomically with
provenance; its published files go to `outputs/<scene>/`. A lock per scene serialises runs on
the same scene; different scenes run in parallel.

No stage reads a damaged artifact: before an artifact is used (cached, or as an input) its
checksum manifest gets the cheap check (`pipeline.integrity`); a damaged one is moved aside
(`.damaged-<key>-<time>.zarr`, kept) and recomputed. A stage that fails while reading its inputs
gets them checked in depth; a damaged one is healed the same way and the stage runs once more.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import fcntl
import functools
import json
import importlib.metadata
import os
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .atomic import write_atomic
from .config import Config, load_config, resolve_params
from .graph import Graph, GraphError
from .keys import KEY_SCHEME, CanonicalError, CodeIndex, FileFingerprints, canonical_json, code_changes, stage_key
from .integrity import Damage, summary
from .progress import ProgressUI, format_table
from .stage import Context, Inputs, Outputs, StageError, key_params
from .objstore import is_remote, local_state_dir, open_store
from .store import Store, cache_root, outputs_root

PUBLISHED_PREFIX = "published__"


class RunError(Exception):
    """A run that cannot go on; the message says which stage and why."""


class DataError(RunError):
    """Found while setting up: a problem of the data or the file system (exit 1), not of the
    command line or config (exit 2)."""


# Stages at once in a local run (`econsg run -j`): two, so a scene's independent branches (on the
# demo: the CRR chain and the autoencoder beside splat_rgb) share the machine.
DEFAULT_JOBS = 2


@dataclass
class Planned:
    name: str
    key: str
    params: Any
    key_params: dict
    input_keys: dict[str, str]
    files: list[str]
    code: dict[str, str] = field(default_factory=dict)
    libraries: dict[str, str] = field(default_factory=dict)

    @property
    def inputs(self) -> tuple[str, ...]:
        """The stages this one reads with these params (its key covers exactly their keys)."""
        return tuple(self.input_keys)


@dataclass
class StageStatus:
    name: str
    state: str  # fresh | stale | missing | damaged
    key: str
    reasons: list[str] = field(default_factory=list)


@dataclass
class StageResult:
    name: str
    action: str  # cached | ran
    seconds: float
    key: str


@dataclass
class RunResult:
    scene: str
    results: list[StageResult]

    def table(self) -> str:
        rows = [[r.name, r.action, f"{r.seconds:.2f}"] for r in self.results]
        return format_table(rows, ["stage", "cached or ran", "seconds"])

    @property
    def ran(self) -> list[str]:
        return [r.name for r in self.results if r.action == "ran"]


@functools.lru_cache(maxsize=1)
def cpu_vector_level() -> str:
    """The machine and the vector extensions that change a CPU run's roundings (provenance, never
    in a key): the same code gives other last bits with AVX-512 than with AVX2 (torch's kernels
    dispatch on it, GCC's -march=native contracts and vectorises for it), so an artifact says
    which it was made with, e.g. "x86_64 avx512f avx2 fma"."""
    import platform

    machine = platform.machine() or "unknown"
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    wanted = ("avx512f", "avx2", "fma", "sse4_2", "asimd", "sve")
    return " ".join([machine] + [f for f in wanted if f in flags])


def _code_version() -> str:
    try:
        version = importlib.metadata.version("econsg")
    except importlib.metadata.PackageNotFoundError:
        version = "0+unknown"
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True,
                               cwd=Path(__file__).resolve().parent, timeout=5).stdout.strip()
        if sha:
            version += f"+g{sha}" + (".dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return version


def _code_hash(code: dict[str, str]) -> str:
    import hashlib

    return hashlib.sha256(canonical_json(code).encode()).hexdigest()


class _PeakRSS:
    """Samples this process's resident memory while a stage runs."""

    def __init__(self, interval: float = 0.05):
        import psutil

        self._proc = psutil.Process()
        self.interval = interval
        self.peak = self._proc.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, self._proc.memory_info().rss)

    def __enter__(self) -> "_PeakRSS":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._proc.memory_info().rss)


def _fmt(value: Any) -> str:
    return canonical_json(value) if not isinstance(value, str) else value


def _param_changes(old: Any, new: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted name, old, new) for every leaf param that differs, nested params included."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(_param_changes(a, b, f"{prefix}{k}."))
        elif canonical_json(a if not isinstance(a, tuple) else list(a)) != canonical_json(b):
            out.append((f"{prefix}{k}", a, b))
    return out


class Session:
    """A config resolved against the graph: params and keys of every stage, and the store."""

    def __init__(self, config_path: str | Path, overrides: Iterable[str] = (), package: str | None = None,
                 cache: Path | str | None = None, outputs: Path | None = None):
        self.graph = Graph.load(package)
        self.project = self.graph.project
        self.config: Config = load_config(config_path)
        self.overrides = list(overrides)
        self.params = resolve_params(self.graph, self.config, self.overrides)
        root = cache if cache else cache_root()
        self.cache = root if is_remote(root) else Path(root)  # a folder or s3://bucket/prefix
        self.outputs_dir = (Path(outputs) if outputs else outputs_root()) / self.config.name
        if not is_remote(self.cache):
            check_folder(self.cache, "cache", "ECONSG_CACHE")
        check_folder(self.outputs_dir.parent, "outputs", "ECONSG_OUTPUTS")
        self._intact: set[tuple[str, str]] = set()  # artifacts that passed the cheap check
        self._damaged: set[tuple[str, str]] = set()  # artifacts this session moved aside
        self._active: dict[str, Any] = {}  # the arguments of the run in progress
        self.store = open_store(self.cache, self.config.name, self.project.frame_dims)
        local = local_state_dir(self.cache)  # this machine's memos (the cache folder itself, or a temp dir)
        self.fingerprints = FileFingerprints(local / ".fingerprints.json")
        self.graph.use_code_index(CodeIndex(self.project.root, self.project.first_party,
                                            local / ".code-index.json"))
        self.plan: dict[str, Planned] = {}
        for name, spec in self.graph.stages.items():
            params = self.params[name]
            kp = key_params(params)
            try:
                reads = spec.inputs_for(params)
            except GraphError as exc:
                raise RunError(str(exc)) from None
            inputs = {i: self.plan[i].key for i in reads}
            try:
                code = self.graph.closure(name).code
            except (OSError, SyntaxError, ValueError) as exc:
                raise RunError(f"{name}: cannot read the code it runs: {exc}") from None
            libraries = self.graph.libraries(name)
            files = []
            try:
                raw = spec.raw_inputs(params)
            except StageError as exc:
                raise DataError(str(exc)) from None
            for p in raw:
                try:
                    files.append(self.fingerprints.content_hash(p))
                except OSError as exc:
                    raise DataError(f"{name}: cannot read raw input {p}: {exc.strerror or exc}") from None
            try:
                key = stage_key(name, spec.version, code, kp, inputs, files, libraries)
            except CanonicalError as exc:  # NaN / inf in a param: no key can name it
                raise RunError(f"{config_path}: {self.project.section(name)}: "
                               f"{str(exc).replace('value.params.', '')}") from None
            self.plan[name] = Planned(name, key, params, kp, inputs, files, code, libraries)
        try:
            self.fingerprints.save()
            self.graph.code_index().save()
        except OSError:
            pass  # a read-only cache still answers status; the memos only save re-hashing

    @property
    def scene(self) -> str:
        return self.config.name

    # status ----------------------------------------------------------------------------------
    def status(self) -> list[StageStatus]:
        out: list[StageStatus] = []
        for name, planned in self.plan.items():
            if self.store.present(name, planned.key):
                damages = self.store.check(name, planned.key)
                if damages:
                    out.append(StageStatus(name, "damaged", planned.key, [f"damaged: {summary(damages)}"]))
                else:
                    note = []
                    try:
                        attrs = self.store.read_attrs(name, planned.key)
                        if attrs.get("reproducible") is False:
                            note = ["fresh, but not bit-reproducible (made where float atomics reorder sums, e.g. CUDA)"]
                        made_on, here = attrs.get("cpu"), cpu_vector_level()
                        if attrs.get("device", "cpu") == "cpu" and made_on and made_on != here:
                            note.append(f"fresh, made on {made_on} (this machine: {here}): rerun here, it "
                                        "would give other last bits")
                    except (OSError, ValueError):
                        pass
                    out.append(StageStatus(name, "fresh", planned.key, note))
                continue
            latest = self.store.latest(name)
            if latest is None or not self.store.exists(name, latest):
                out.append(StageStatus(name, "missing", planned.key, ["never run"]))
                continue
            try:
                reasons = self._reasons(name, latest)
            except (OSError, ValueError, AttributeError):
                reasons = [f"the previous artifact {latest[:12]} is unreadable"]
            out.append(StageStatus(name, "stale", planned.key, reasons))
        return out

    # integrity -------------------------------------------------------------------------------
    def _usable(self, name: str, key: str, log) -> bool:
        """The artifact is there and passes the cheap check; a damaged one is moved aside."""
        if (name, key) in self._intact:
            return True
        if not self.store.present(name, key):
            return False
        damages = self.store.check(name, key)
        if damages:
            self._set_aside(name, key, damages, log)
            return False
        self._intact.add((name, key))
        return True

    def _set_aside(self, name: str, key: str, damages: list[Damage], log) -> None:
        self._intact.discard((name, key))
        self._damaged.add((name, key))
        moved = self.store.move_aside(name, key)
        log(f"[bold yellow]![/] {name}: artifact {key[:12]} is damaged ({summary(damages)}); "
            f"moved aside to {moved.name}, recomputing")

    def _heal_inputs(self, name: str, exc: BaseException, stages: Iterable[str], log) -> bool:
        """After `name` failed with `exc`: check the artifacts it read in depth; move the damaged
        ones aside. True when one was (the caller recomputes and retries)."""
        healed = False
        for a in stages:
            key = self.plan[a].key
            if not self.store.present(a, key):
                continue
            damages = self.store.check(a, key, deep=True)
            if damages:
                log(f"[bold yellow]![/] {name}: reading {a} failed ({type(exc).__name__}: {exc})")
                self._set_aside(a, key, damages, log)
                healed = True
        return healed

    def _reasons(self, name: str, old_key: str) -> list[str]:
        spec = self.graph[name]
        planned = self.plan[name]
        old = self.store.read_attrs(name, old_key)
        section = self.project.section(name)
        if old.get("key_scheme") != KEY_SCHEME:
            return [f"key scheme {old.get('key_scheme')} -> {KEY_SCHEME} (the caching rule changed)"]
        reasons = []
        if old.get("version") != spec.version:
            reasons.append(f"VERSION {old.get('version')} -> {spec.version}")
        reasons.extend(code_changes(old.get("code", {}), planned.code))
        old_libs = old.get("key_libraries", {})
        for lib in sorted(set(old_libs) | set(planned.libraries)):
            if old_libs.get(lib) != planned.libraries.get(lib):
                reasons.append(f"library {lib} {old_libs.get(lib, '<absent>')} -> {planned.libraries.get(lib, '<absent>')}")
        old_params = old.get("key_params", {})
        for k, a, b in _param_changes(old_params, planned.key_params):
            reasons.append(f"params changed: {section}.{k} {_fmt(a)} -> {_fmt(b)}")
        old_inputs = old.get("input_keys", {})
        for i, k in planned.input_keys.items():
            if old_inputs.get(i) != k:
                reasons.append(f"input {i} changed")
        if old.get("files", []) != planned.files:
            reasons.append("raw input files changed")
        return reasons or ["key changed"]

    # the graph as these params draw it ---------------------------------------------------------
    def ancestors(self, name: str) -> list[str]:
        """Every stage `name` reads, directly or not, with this config's params (a stage's
        `inputs_for` may drop edges of its INPUTS), in graph order."""
        return self.graph.ancestors(name, lambda n: self.plan[n].inputs)

    def descendants(self, name: str) -> list[str]:
        """Every stage that reads `name`, directly or not, with this config's params."""
        return self.graph.descendants(name, lambda n: self.plan[n].inputs)

    def forced(self, force: Iterable[str]) -> set[str]:
        """The stages `--force` reruns: each named one and its descendants."""
        out: set[str] = set()
        for f in force:
            out.add(self.graph[f].name)
            out.update(self.descendants(f))
        return out

    # running ---------------------------------------------------------------------------------
    def select(self, until: str | None = None, only: str | None = None) -> list[str]:
        if only:
            self.graph[only]
            return [only]
        if until:
            return self.ancestors(until) + [until]
        return self.graph.names

    def lock(self, wait: bool, log) -> Any:
        return scene_lock(self.store, wait, log)

    def run(self, until: str | None = None, only: str | None = None, force: Iterable[str] = (),
            variant: str = "", wait: bool = True, ui: ProgressUI | None = None,
            device: str = "auto", threads: int | None = None, jobs: int = 1) -> RunResult:
        """Run the stale stages of the selection; `jobs` > 1 runs up to that many at once, each as
        soon as the stages it reads are done (threads of this process: every stage sees the same
        torch thread count as alone, so the arrays are the same bytes as a one-at-a-time run)."""
        ui = ui or ProgressUI(enabled=False)
        selected = self.select(until, only)
        forced = self.forced(force)
        with self.lock(wait, ui.log):
            self.store.clean_stale_temporaries()
            with ui:
                self._active = dict(ui=ui, variant=variant, device=device, threads=threads,
                                    run_id=f"{os.getpid()}-{time.time_ns():x}")
                results = self._schedule(selected, forced, ui, variant, device, threads, max(1, int(jobs)))
        return RunResult(self.scene, results)

    def _schedule(self, selected: list[str], forced: set[str], ui: ProgressUI, variant: str, device: str,
                  threads: int | None, jobs: int) -> list[StageResult]:
        """Settle cached stages here and run stale ones on up to `jobs` threads, in graph order
        among the ready; the first failure stops new starts, lets the running finish, and raises."""
        from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait as wait_any

        done: dict[str, StageResult] = {}
        pending = list(selected)
        running: dict[Any, tuple[str, float]] = {}
        failure: tuple[str, float, BaseException] | None = None

        def ordered(extra: list[StageResult] = ()) -> list[StageResult]:
            return [done[n] for n in selected if n in done] + list(extra)

        def ready(name: str) -> bool:
            return all(i in done or i not in selected for i in self.plan[name].inputs)

        ui.resume()  # a display reused after an interrupted run
        pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="econsg-stage") if jobs > 1 else None
        try:
            while pending or running:
                progressed = True
                while failure is None and progressed and len(running) < jobs:
                    progressed = False
                    for name in pending:
                        if not ready(name):
                            continue
                        pending.remove(name)
                        progressed = True
                        planned, t0 = self.plan[name], time.perf_counter()
                        if name not in forced and self._usable(name, planned.key, ui.warn):
                            if self._cached(name, planned.key, variant, ui.warn):
                                done[name] = StageResult(name, "cached", time.perf_counter() - t0, planned.key)
                                break
                        if pool is None:  # one at a time, in this thread
                            try:
                                self._run_stage(name, planned, ui, variant, device, threads)
                            except RunError as exc:  # the stages done so far, for a many-scene table
                                exc.results = ordered([StageResult(name, "failed", time.perf_counter() - t0, planned.key)])
                                raise
                            done[name] = StageResult(name, "ran", time.perf_counter() - t0, planned.key)
                        else:
                            running[pool.submit(self._run_stage, name, planned, ui, variant, device, threads)] = (name, t0)
                        break
                if not running:
                    if failure is None and pending:  # cannot happen: the selection is closed under inputs
                        raise RunError(f"stages {pending} wait on inputs that are not selected")
                    break
                finished, _ = wait_any(list(running), timeout=0.5, return_when=FIRST_COMPLETED)
                for fut in finished:
                    name, t0 = running.pop(fut)
                    exc = fut.exception()
                    if exc is None:
                        done[name] = StageResult(name, "ran", time.perf_counter() - t0, self.plan[name].key)
                    elif failure is None:
                        failure = (name, time.perf_counter() - t0, exc)
                        if not isinstance(exc, Exception):  # interrupted inside: stop the others too
                            ui.cancel()
                if failure is not None:
                    pending.clear()
        except BaseException:
            if running:  # Ctrl-C (or a bug here): the running stages stop at their next progress step
                ui.cancel()
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
            raise
        if pool is not None:
            pool.shutdown(wait=True)
        if failure is not None:
            name, seconds, exc = failure
            if isinstance(exc, RunError):
                exc.results = ordered([StageResult(name, "failed", seconds, self.plan[name].key)])
            raise exc
        return ordered()

    def _cached(self, name: str, key: str, variant: str, log) -> bool:
        """Point `latest` at a cached artifact and bring back its files; False when reading it
        failed on damage (moved aside, to be recomputed)."""
        self.store.set_latest(name, key, variant)
        try:
            self._republish(name, key)
        except Exception as exc:  # noqa: BLE001 - a read that fails on damage heals; others raise
            if not self._heal_inputs(name, exc, [name], log):
                raise
            return False
        return True

    def _open_inputs(self, name: str) -> Inputs:
        """The declared INPUTS of `name` (fenced from ground truth unless it may read it) and the
        provenance attributes of all its ancestors."""
        spec = self.graph[name]
        artifacts, provenance = {}, {}
        log = self._active.get("ui", ProgressUI(enabled=False)).warn
        declared = self.plan[name].inputs
        for a in self.ancestors(name):
            key = self.plan[a].key
            if not self._usable(a, key, log):
                if not self._active or (a, key) not in self._damaged:
                    raise RunError(f"{name}: its input {a} is missing for this config "
                                   f"(run `econsg run {self.config.path} --until {a}` first)")
                self._recompute(a)
            if a in declared:
                try:
                    artifacts[a] = self.store.open(a, key)
                except Exception as exc:  # noqa: BLE001 - metadata that parses but zarr refuses
                    self._set_aside(a, key, [Damage("<artifact>", f"does not open: {type(exc).__name__}: {exc}")], log)
                    self._recompute(a)
                    artifacts[a] = self.store.open(a, key)
            provenance[a] = self.store.read_attrs(a, key)
        return Inputs(artifacts, reader=name, provenance=provenance, ground_truth=spec.reads_ground_truth,
                      declared=declared)

    def _recompute(self, name: str) -> None:
        """Run an input stage again (its artifact was damaged) within this run."""
        a = self._active
        self._run_stage(name, self.plan[name], a["ui"], a["variant"], a["device"], a["threads"])

    def _resolve_device(self, device: str) -> str:
        resolve = self.project.resolve_device
        if resolve is None:
            return "cpu" if device == "auto" else device
        return resolve(device)

    def _run_stage(self, name: str, planned: Planned, ui: ProgressUI, variant: str, device: str,
                   threads: int | None, retry: bool = True) -> None:
        try:
            self._run_stage_once(name, planned, ui, variant, device, threads)
        except (StageError, RunError):
            raise
        except Exception as exc:  # noqa: BLE001 - a failed read of a damaged input heals; others raise
            if not (retry and self._heal_inputs(name, exc, self.plan[name].inputs, ui.warn)):
                raise
            self._run_stage(name, planned, ui, variant, device, threads, retry=False)

    def _run_stage_once(self, name: str, planned: Planned, ui: ProgressUI, variant: str, device: str,
                        threads: int | None) -> None:
        spec = self.graph[name]
        inputs = self._open_inputs(name)
        ui.stage = name  # the default label (one stage at a time); bars get their stage explicitly
        ui.log(f"[bold cyan]>[/] {name} running (key {planned.key[:12]})")
        factory = functools.partial(ui.factory, stage=name)
        ctx = Context(device=self._resolve_device(device), threads=threads, progress_factory=factory,
                      log=lambda msg: ui.log(f"  {name}: {msg}"), scene=self.scene)
        started_unix = time.time()
        started = _dt.datetime.fromtimestamp(started_unix, _dt.timezone.utc).isoformat(timespec="seconds")
        t0 = time.perf_counter()
        with _PeakRSS() as rss:
            try:
                outputs = spec.run(planned.params, inputs, ctx)
            except StageError as exc:
                raise RunError(f"stage {name} failed: {exc}") from None
            if not isinstance(outputs, Outputs):
                raise RunError(f"stage {name}: run() returned {type(outputs).__name__}, expected Outputs")
            for fname, data in outputs.files.items():
                outputs.add(PUBLISHED_PREFIX + fname, np.frombuffer(data, dtype=np.uint8), ("byte",))
            attrs = {
                "stage": name, "key": planned.key, "key_scheme": KEY_SCHEME, "version": spec.version,
                "params": dataclasses.asdict(planned.params), "key_params": planned.key_params,
                "input_keys": planned.input_keys, "files": planned.files,
                "code": planned.code, "source_hash": _code_hash(planned.code), "code_version": _code_version(),
                "key_libraries": planned.libraries, "libraries": planned.libraries,
                "device": ctx.device, "cpu": cpu_vector_level(), "started": started,
                "published": sorted(outputs.files),
                # when, and in which run: the report draws the stages of one run on a time line
                "started_unix": round(started_unix, 3), "run_id": self._active.get("run_id", ""),
            }
            # the stage's own figures first, provenance on top so a stage cannot overwrite it
            self.store.write(name, planned.key, outputs, attrs={**attrs, "duration_s": 0.0,
                                                                "peak_rss_gb": 0.0},
                             progress=factory, replace=True, finalize=lambda: {
                                 "duration_s": round(time.perf_counter() - t0, 3),
                                 "peak_rss_gb": round(rss.peak / 2 ** 30, 3)})
        self._intact.add((name, planned.key))
        self.store.set_latest(name, planned.key, variant)
        self._publish(outputs.files, name, planned.key)
        seconds = time.perf_counter() - t0
        ui.log(f"[bold green]+[/] {name} ran in {seconds:.1f} s")

    # outputs/<scene>/.published.json: which artifact (stage, key) wrote each published file, so a
    # cached stage whose artifact is not the one that wrote the file republishes it
    PUBLISHED_INDEX = ".published.json"

    def _published_index(self) -> dict[str, str]:
        try:
            return json.loads((self.outputs_dir / self.PUBLISHED_INDEX).read_text())
        except (OSError, ValueError):
            return {}

    _publish_lock = threading.Lock()  # stages running at once update one index

    def _publish(self, files: dict[str, bytes], stage: str = "", key: str = "") -> None:
        if not files:
            return
        with self._publish_lock:
            self._publish_locked(files, stage, key)

    def _publish_locked(self, files: dict[str, bytes], stage: str, key: str) -> None:
        self.outputs_dir.mkdir(parents=True, exist_ok=True)
        index = self._published_index()
        for fname, data in files.items():
            target = self.outputs_dir / fname
            target.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(target, data)
            index[fname] = f"{stage}/{key}"
        write_atomic(self.outputs_dir / self.PUBLISHED_INDEX, json.dumps(index, indent=1, sort_keys=True))

    def _republish(self, name: str, key: str) -> None:
        """Bring back the stage's published files that are missing, or were written by another
        artifact (e.g. an ablation row's) than the cached one now `latest`."""
        attrs = self.store.read_attrs(name, key)
        names = attrs.get("published") or []
        if not names:
            return
        index = self._published_index()
        stale = [f for f in names if not (self.outputs_dir / f).exists() or index.get(f) != f"{name}/{key}"]
        if not stale:
            return
        art = self.store.open(name, key)
        self._publish({f: art.np(PUBLISHED_PREFIX + f).tobytes() for f in stale}, name, key)

    def stage_inputs(self, name: str) -> Inputs:
        """What stage `name` reads when it runs (its declared inputs, every ancestor's provenance),
        from this config's cache: for a tool that rebuilds a stage's output beside the runner (the
        removal benchmark's report); a RunError naming what to run when an input is missing."""
        return self._open_inputs(name)

    def open_latest(self, stage: str) -> Any:
        """The artifact of `stage` for this config, or a clear error naming what to run."""
        self.graph[stage]
        key = self.plan[stage].key
        if not self.store.present(stage, key):
            raise RunError(f"stage {stage} has not been run for {self.config.path} with these params "
                           f"(run `econsg run {self.config.path} --until {stage}`)")
        damages = self.store.check(stage, key)
        if damages:
            raise RunError(f"stage {stage}: its artifact {key[:12]} is damaged ({summary(damages)}); "
                           f"`econsg run {self.config.path}` moves it aside and recomputes it")
        try:
            return self.store.open(stage, key)
        except Exception as exc:  # noqa: BLE001 - metadata zarr refuses
            raise RunError(f"stage {stage}: its artifact {key[:12]} does not open ({type(exc).__name__}: "
                           f"{exc}); `econsg verify {self.config.path} {stage}` checks it") from None

    def verify(self, stage: str | None = None) -> list[tuple[str, str, list[Damage]]]:
        """Deep check of this config's artifacts (or one stage's): (stage, key, damages) each;
        stages not run yet are left out."""
        names = [self.graph[stage].name] if stage else self.graph.names
        out = []
        for name in names:
            key = self.plan[name].key
            if self.store.present(name, key):
                out.append((name, key, self.store.check(name, key, deep=True)))
        return out


@contextlib.contextmanager
def scene_lock(store: Store, wait: bool, log) -> Any:
    """Hold the scene's lock (`cache/<scene>/.lock`): runs and `gc` of one scene never overlap."""
    store.scene_dir.mkdir(parents=True, exist_ok=True)
    path = store.scene_dir / ".lock"
    with open(path, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            if not wait:
                raise RunError(f"scene {store.scene!r} is being run by {holder} (lock {path}); "
                               "try again later or drop --no-wait to wait") from None
            log(f"waiting for {holder} to finish running scene {store.scene!r} (lock {path}) ...")
            fcntl.flock(fh, fcntl.LOCK_EX)
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        try:
            yield
        finally:
            fh.seek(0)
            fh.truncate()
            fcntl.flock(fh, fcntl.LOCK_UN)


def check_folder(path: Path, what: str, env: str) -> None:
    """The cache / outputs root must be a folder (or not exist yet): a one-line error otherwise."""
    for p in [path, *path.parents]:
        if p.exists():
            if not p.is_dir():
                raise DataError(f"{what} folder {path}: {p} is a file, not a folder (set {env} to a folder)")
            return
