"""`econsg`: run a scene config through the stage graph, inspect what it made, clean the cache."""

from __future__ import annotations

import atexit
import gc
import importlib
import os

# Idle OpenMP workers of torch spin by default and starve the busy threads on a small shared
# machine; must be set before the OpenMP runtime starts (before torch is imported).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# At exit CPython's last garbage collection walks every object torch (and transformers) made:
# 0.4-1 s of a command's wall time, for memory the OS takes back anyway. Freezing them first skips
# that walk; reference-counted objects are still released and atexit / weakref finalizers still run.
atexit.register(gc.freeze)
import shutil
import sys
from pathlib import Path
from typing import List, Optional

import numpy as np
import typer
from rich.console import Console

from .config import ConfigError, param_docs
from .graph import Graph, GraphError
from .progress import ProgressUI, format_table
from .integrity import check as check_artifact, summary
from .runner import DEFAULT_JOBS, DataError, RunError, Session, check_folder, scene_lock
from .project import ProjectError, load_project
from .store import Store, cache_root, dir_size

app = typer.Typer(
    help="econSG: open-vocabulary 3D semantic Gaussians as a staged, cached pipeline.",
    no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]})
err = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)

ConfigArg = typer.Argument(..., help="A scene config, e.g. configs/demo.yaml.", exists=False)
SetOpt = typer.Option(None, "--set", help="Override a param: stage.param=value (repeatable).")


def fail(msg: str, code: int = 1) -> None:
    err.print(f"[bold red]error:[/] {msg}", highlight=False)
    raise typer.Exit(code)


def _os_error(exc: OSError) -> str:
    """One line for a file-system failure: the path and what the OS said."""
    where = exc.filename or "a file"
    what = exc.strerror or str(exc)
    hint = {28: " (the disk is full)", 30: " (read-only file system)", 13: " (no permission to write there)"}
    return f"{where}: {what}{hint.get(exc.errno or 0, '')}"


def _cache_folder(root: Path) -> None:
    try:
        check_folder(root, "cache", "ECONSG_CACHE")
    except DataError as exc:
        fail(str(exc), 1)


def _session(config: Path, overrides: Optional[List[str]]) -> Session:
    try:
        return Session(config, overrides or [])
    except (ConfigError, GraphError, ProjectError) as exc:
        fail(str(exc), 2)
    except RunError as exc:
        fail(str(exc), 1)
    except OSError as exc:
        fail(_os_error(exc), 1)
    except UnicodeDecodeError as exc:
        fail(f"{config}: not UTF-8 text (byte {exc.start}); expected a YAML scene config", 2)
    raise AssertionError


def _check_cache() -> None:
    """An object-store cache must answer before anything runs: a clear error naming the URL."""
    from .objstore import CacheError, check, is_remote

    root = cache_root()
    if is_remote(root):
        try:
            check(str(root))
        except CacheError as exc:
            fail(str(exc), 2)


@app.command()
def run(configs: Optional[List[Path]] = typer.Argument(None, help="Scene config(s), e.g. configs/demo.yaml."),
        until: Optional[str] = typer.Option(None, "--until", help="Run this stage and what it needs."),
        only: Optional[str] = typer.Option(None, "--only", help="Run only this stage, from cached inputs."),
        force: Optional[List[str]] = typer.Option(None, "--force", help="Rerun this stage and its descendants."),
        set_: Optional[List[str]] = SetOpt,
        no_wait: bool = typer.Option(False, "--no-wait", help="Fail instead of waiting for a run on the same scene."),
        device: str = typer.Option("auto", "--device", help="auto, cpu or cuda (not part of any key)."),
        variant: str = typer.Option("", "--variant", help="Name the pointers of this run latest.<variant> (ablations)."),
        suite: Optional[Path] = typer.Option(None, "--suite", help="A suite file: configs x rows of --set overrides."),
        executor: str = typer.Option("local", "--executor", help="local (in this process) or dask."),
        scheduler: Optional[str] = typer.Option(None, "--scheduler", help="A running Dask scheduler, e.g. tcp://host:8786 (implies --executor dask)."),
        workers: Optional[int] = typer.Option(None, "--workers", help="LocalCluster workers (default: sized to this machine)."),
        threads_per_worker: Optional[int] = typer.Option(None, "--threads-per-worker", help="LocalCluster threads per worker."),
        jobs: int = typer.Option(DEFAULT_JOBS, "--jobs", "-j", min=1, help="Local executor: run up to this many stages at once, each when its inputs are done (the arrays do not depend on it)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress display.")) -> None:
    """Run the stale stages of one or many scene configs (or a suite) and print what ran."""
    if until and only:
        fail("--until and --only exclude each other", 2)
    configs = list(configs or [])
    if not configs and not suite:
        fail("give a scene config (econsg run configs/demo.yaml) or --suite FILE", 2)
    if executor not in ("local", "dask"):
        fail(f"--executor {executor!r}: expected local or dask", 2)
    _check_cache()
    if len(configs) == 1 and not suite and executor == "local" and not scheduler:
        _run_one(configs[0], until, only, force, set_, no_wait, device, variant, quiet, jobs)
        return
    _run_many(configs, suite, until, only, force, set_, no_wait, device, variant, executor, scheduler,
              workers, threads_per_worker, quiet, jobs)


def _run_one(config, until, only, force, set_, no_wait, device, variant, quiet, jobs: int = 1) -> None:
    s = _session(config, set_)
    for opt, name in [("--until", until), ("--only", only)] + [("--force", f) for f in force or []]:
        if name is not None:
            try:
                s.graph[name]
            except GraphError as exc:
                fail(f"{opt} {name}: {exc}", 2)
    ui = ProgressUI(console=err, enabled=not quiet)
    try:
        result = s.run(until=until, only=only, force=force or [], variant=variant, wait=not no_wait,
                       ui=ui, device=device, jobs=jobs)
    except (RunError, GraphError) as exc:
        fail(str(exc), 1)
    except OSError as exc:
        fail(_os_error(exc), 1)
    except KeyboardInterrupt:
        fail("interrupted; finished stages are cached, the interrupted ones left no artifact", 130)
    if not result.ran:
        err.print(f"all {len(result.results)} stages are cached for scene {s.scene!r}; nothing to run")
    out.print(result.table(), highlight=False)
    published = sorted(p for p in s.outputs_dir.glob("*") if p.is_file() and not p.name.startswith(".")) if s.outputs_dir.exists() else []
    if published:
        err.print("outputs: " + ", ".join(str(p) for p in published), highlight=False)


def _run_many(configs, suite, until, only, force, set_, no_wait, device, variant, executor, scheduler,
              workers, threads_per_worker, quiet, jobs: int = DEFAULT_JOBS) -> None:
    from .executors import ExecutorError, make_executor
    from .suite import SuiteError, inline_suite, jobs, load_suite

    try:
        plan = load_suite(suite) if suite else inline_suite(configs, set_ or [], until, only, variant, force or [])
        if suite and configs:
            plan.configs += inline_suite(configs).configs
        if suite and (set_ or until or only or force or variant):
            for row in plan.rows:  # command-line options apply to every row of the suite
                row.overrides += list(set_ or [])
                row.until, row.only = until or row.until, only or row.only
                row.force += list(force or [])
                row.variant = variant or row.variant
        todo = jobs(plan, lambda c, o: Session(c, o))
    except SuiteError as exc:
        fail(str(exc), 2)
    except (ConfigError, GraphError, RunError) as exc:
        fail(str(exc), 2)
    ui = ProgressUI(console=err, enabled=not quiet)
    ex = make_executor(executor, scheduler, workers, threads_per_worker, jobs)
    if hasattr(ex, "log"):
        ex.log = ui.log
    try:
        result = ex.run(todo, ui, device=device, wait=not no_wait)
    except (ExecutorError, RunError, GraphError) as exc:
        fail(str(exc), 1)
    except KeyboardInterrupt:
        fail("interrupted; finished stages are cached, the interrupted ones left no artifact", 130)
    finally:
        if hasattr(ex, "close"):
            ex.close()
    if not result.ran and not result.failed:
        err.print(f"all {len(result.rows)} stages of {len(todo)} runs are cached; nothing to run")
    out.print(result.table(), highlight=False)
    for r in result.rows:
        if r.action == "failed":
            err.print(f"[bold red]error:[/] {r.error} (scene {r.scene}" + (f", row {r.label}" if r.label else "")
                      + f", worker {r.worker})", highlight=False)
    if result.failed:
        raise typer.Exit(1)


@app.command()
def status(config: Path = ConfigArg, set_: Optional[List[str]] = SetOpt) -> None:
    """Each stage: fresh, stale or missing, and why."""
    _check_cache()
    s = _session(config, set_)
    rows = []
    for st in s.status():
        rows.append([st.name, st.state, st.key[:12], "; ".join(st.reasons)])
    out.print(format_table(rows, ["stage", "state", "key", "why"]), highlight=False, markup=False)
    for name, why in s.graph.skipped.items():
        out.print(f"{name}: not in the graph ({why})", highlight=False)


@app.command()
def verify(config: Optional[Path] = typer.Argument(None, help="A scene config; without one, every artifact in the cache."),
           stage: Optional[str] = typer.Argument(None, help="Only this stage's artifact."),
           report_only: bool = typer.Option(False, "--report-only", help="Leave damaged artifacts in place."),
           set_: Optional[List[str]] = SetOpt) -> None:
    """Check every checksum of the artifacts (of a config, or the whole cache); exit 1 on damage.

    A damaged artifact is moved aside (`.damaged-<key>-<time>.zarr`), so the next run recomputes it."""
    if config is None:
        from .objstore import is_remote, list_scenes, open_store

        root = cache_root()
        if stage:
            fail("verify: a STAGE needs a CONFIG before it", 2)
        if is_remote(root):
            _check_cache()
            stores = [open_store(root, sc) for sc in list_scenes(root)]
            found = [(store, st, key, store.check(st, key, deep=True)) for store in stores
                     for st, key, _ in store.artifacts() if store.present(st, key)]
        else:
            _cache_folder(root)
            stores = [Store(root, sc.name) for sc in sorted(p for p in root.iterdir() if p.is_dir())] if root.exists() else []
            found = [(store, st, key, check_artifact(path, deep=True)) for store in stores
                     for st, key, path in store.artifacts()]
    else:
        s = _session(config, set_)
        try:
            found = [(s.store, name, key, damages) for name, key, damages in s.verify(stage)]
        except GraphError as exc:
            fail(str(exc), 2)
    damaged = 0
    for store, name, key, damages in found:
        label = f"{store.scene}/{name}"
        if not damages:
            out.print(f"ok       {label} {key[:12]}", highlight=False, markup=False)
            continue
        damaged += 1
        line = f"damaged  {label} {key[:12]}: {summary(damages, limit=10)}"
        if not report_only:
            try:
                with scene_lock(store, True, lambda msg: err.print(msg, highlight=False)):
                    moved = store.move_aside(name, key)
                line += f"; moved aside to {moved.name}, the next run recomputes it"
            except OSError as exc:
                line += f"; could not move it aside ({_os_error(exc)})"
        out.print(line, highlight=False, markup=False)
    out.print(f"{len(found)} artifacts checked, {damaged} damaged", highlight=False)
    if damaged:
        raise typer.Exit(1)


@app.command()
def dag(mermaid: bool = typer.Option(False, "--mermaid", help="Print a Mermaid flowchart."),
        markdown: bool = typer.Option(False, "--markdown", help="Print a Markdown table (the README's).")) -> None:
    """The stage graph the runner follows: each stage, every stage it reads, and which read ground truth."""
    try:
        g = Graph.load()
    except (GraphError, ProjectError) as exc:
        fail(str(exc), 2)
    out.print(g.mermaid() if mermaid else g.markdown() if markdown else g.text(), highlight=False, markup=False)


@app.command()
def params(config: Path = ConfigArg, stage: Optional[str] = typer.Argument(None, help="One stage."),
           set_: Optional[List[str]] = SetOpt) -> None:
    """Every param of every stage (or one): resolved value, default and help."""
    s = _session(config, set_)
    names = [stage] if stage else s.graph.names
    for name in names:
        try:
            spec = s.graph[name]
        except GraphError as exc:
            fail(str(exc), 2)
        section = s.project.section(name)
        out.print(f"[bold]{section}[/]  ({spec.summary})")
        _print_params(section, spec.params_cls, s.params[name])


def _print_params(prefix: str, cls: type, resolved, indent: str = "  ", defaults=None) -> None:
    """One line per field with value, default and help; a nested block's fields under it (their
    defaults are the stage's, e.g. splat_rgb's CPU schedule, not the block's own)."""
    import dataclasses

    for fname, tname, default, doc in param_docs(cls):
        value = getattr(resolved, fname)
        if defaults is not None:
            default = getattr(defaults, fname)
        if dataclasses.is_dataclass(value):
            out.print(f"{indent}{prefix}.{fname}: {tname}\n{indent}    {doc}", highlight=False)
            _print_params(f"{prefix}.{fname}", type(value), value, indent + "  ", default)
            continue
        mark = "" if value == default else f"  (default {default!r})"
        out.print(f"{indent}{prefix}.{fname}: {tname} = {value!r}{mark}\n{indent}    {doc}", highlight=False)


def _stats(arr) -> str:
    if arr.dtype.kind not in "biuf" or arr.size == 0:
        return ""
    lo, hi, total, count = np.inf, -np.inf, 0.0, 0
    step = max(1, arr.chunks[0] if arr.ndim else 1)
    n = arr.shape[0] if arr.ndim else 1
    for i in range(0, n, step):
        block = np.asarray(arr[i:i + step] if arr.ndim else arr[...], dtype=np.float64)
        finite = block[np.isfinite(block)]
        if finite.size:
            lo, hi = min(lo, finite.min()), max(hi, finite.max())
            total += finite.sum()
            count += finite.size
    if not count:
        return "all NaN"
    return f"min {lo:.4g}  max {hi:.4g}  mean {total / count:.4g}"


@app.command()
def show(config: Path = ConfigArg, stage: str = typer.Argument(..., help="The stage whose artifact to show."),
         array: Optional[str] = typer.Argument(None, help="One array of it."),
         png: bool = typer.Option(False, "--png", help="Write a picture of the array (frames side by side)."),
         frame: Optional[List[int]] = typer.Option(None, "--frame", help="Frame(s) to draw (default: up to 8, evenly spaced)."),
         out_path: Optional[Path] = typer.Option(None, "--out", help="Where to write the PNG."),
         set_: Optional[List[str]] = SetOpt) -> None:
    """An artifact: its zarr tree, attributes and array statistics; `--png` draws an array."""
    _check_cache()
    s = _session(config, set_)
    try:
        art = s.open_latest(stage)
    except GraphError as exc:
        fail(str(exc), 2)
    except RunError as exc:
        fail(str(exc), 1)
    path = s.store.artifact_path(stage, art.key)
    if png:
        if not array:
            fail("--png needs an ARRAY (see `econsg show CONFIG STAGE` for the names)", 2)
        _show_png(s, art, array, frame, out_path)
        return
    names = [array] if array else art.names()
    size = s.store.size(stage, art.key) if hasattr(s.store, "size") else dir_size(path)
    out.print(f"[bold]{stage}[/] {path}  ({size / 2 ** 20:.2f} MiB)", highlight=False)
    for name in names:
        try:
            a = art[name]
        except KeyError as exc:
            fail(str(exc.args[0]), 2)
        dims = a.metadata.dimension_names
        out.print(f"  {name}: shape {a.shape} {a.dtype} chunks {a.chunks} dims {dims}  {_stats(a)}",
                  highlight=False)
    if not array:
        attrs = {k: v for k, v in art.attrs.items() if k not in ("params", "libraries", "key_params")}
        out.print("  attributes:", highlight=False)
        for k, v in attrs.items():
            text = repr(v)
            out.print(f"    {k}: {text[:200] + ' ...' if len(text) > 200 else text}", highlight=False, markup=False)
        out.print(f"    params: {art.attrs.get('params')}", highlight=False, markup=False)


def _show_png(s: Session, art, array: str, frames: Optional[List[int]], out_path: Optional[Path]) -> None:
    from .visual import grid, save_png, to_rgb

    try:
        a = art[array]
    except KeyError as exc:
        fail(str(exc.args[0]), 2)
    dims = a.metadata.dimension_names or ()
    # label maps are coloured by the nearest `class_names` list: the artifact's own, else an input's
    num_classes = None
    todo, seen = [art], set()
    while todo and num_classes is None:
        cand = todo.pop(0)
        if "class_names" in cand:
            num_classes = len(cand.strings("class_names"))
            break
        for st, key in (cand.attrs.get("input_keys") or {}).items():
            if (st, key) not in seen and s.store.exists(st, key):
                seen.add((st, key))
                todo.append(s.store.open(st, key))
    beside = (art.attrs.get("show_beside") or {}).get(array, [])
    companions = []
    for ref in beside:
        st, arr_name = ref.split("/", 1)
        if st in s.plan and s.store.exists(st, s.plan[st].key):
            companions.append((ref, s.store.open(st, s.plan[st].key)[arr_name]))
    framed = dims and dims[0] in s.project.frame_dims and a.ndim >= 3 or (a.ndim == 4)
    if framed:
        n = a.shape[0]
        picks = frames or sorted(set(np.linspace(0, n - 1, min(n, 8)).round().astype(int).tolist()))
        bad = [i for i in picks if not 0 <= i < n]
        if bad:
            fail(f"--frame {bad[0]}: {array} has frames 0..{n - 1}", 2)
        if companions:  # one row per frame: the array, then its companions beside it
            rows = [[to_rgb(np.asarray(a[i]), num_classes)] + [to_rgb(np.asarray(c[i]), num_classes) for _, c in companions]
                    for i in picks]
        else:  # a contact sheet, four frames a row
            tiles = [to_rgb(np.asarray(a[i]), num_classes) for i in picks]
            rows = [tiles[j:j + 4] for j in range(0, len(tiles), 4)]
    else:
        rows = [[to_rgb(np.asarray(a[...]), num_classes)]]
    img = grid(rows)
    target = out_path or (s.outputs_dir / "show" / f"{art.stage}_{array}.png")
    target.parent.mkdir(parents=True, exist_ok=True)
    save_png(img, target)
    cols = " | ".join([f"{art.stage}/{array}"] + [r for r, _ in companions])
    out.print(f"wrote {target} ({img.shape[1]}x{img.shape[0]}; columns: {cols})", highlight=False)


@app.command()
def gc(dry_run: bool = typer.Option(False, "--dry-run", help="List what would go, delete nothing."),
       scene: Optional[str] = typer.Option(None, "--scene", help="Only this scene."),
       no_wait: bool = typer.Option(False, "--no-wait", help="Fail instead of waiting for a run on the same scene."),
       upload_grace: float = typer.Option(3600.0, "--upload-grace", help="s3:// only: keep uncommitted uploads younger than this many seconds (a writer may be at work).")) -> None:
    """Delete artifacts that no `latest` pointer names, damaged copies moved aside, and leftovers
    of killed runs; holds each scene's lock, so a run in progress keeps its inputs."""
    from .objstore import is_remote

    root = cache_root()
    if is_remote(root):
        _gc_remote(str(root), dry_run, scene, no_wait, upload_grace)
        return
    _cache_folder(root)
    if not root.exists():
        out.print(f"no cache at {root}")
        return
    scenes = [scene] if scene else sorted(p.name for p in root.iterdir() if p.is_dir())
    if scene and not (root / scene).is_dir():
        fail(f"--scene {scene}: no such scene in {root}", 2)
    freed, count = 0, 0
    try:
        for sc in scenes:
            store = Store(root, sc)
            with scene_lock(store, not no_wait, lambda msg: err.print(msg, highlight=False)):
                if not dry_run:
                    store.clean_stale_temporaries()
                named = store.pointers()
                doomed = [path for stage, key, path in store.artifacts() if key not in named.get(stage, set())]
                doomed += sorted(store.scene_dir.glob("*/.damaged-*.zarr"))
                for path in doomed:
                    size = dir_size(path)
                    freed += size
                    count += 1
                    out.print(f"{'would delete' if dry_run else 'deleted'} {path} ({size / 2 ** 20:.2f} MiB)", highlight=False)
                    if not dry_run:
                        shutil.rmtree(path, ignore_errors=True)
    except RunError as exc:
        fail(str(exc), 1)
    except OSError as exc:
        fail(_os_error(exc), 1)
    out.print(f"{'would free' if dry_run else 'freed'} {freed / 2 ** 20:.2f} MiB in {count} artifacts", highlight=False)


def _gc_remote(url: str, dry_run: bool, scene: Optional[str], no_wait: bool, grace: float) -> None:
    """`gc` on an s3:// cache: unnamed artifacts (marker first, then data) and uploads no marker
    names (killed, lost races, damaged and set aside) once older than `grace` seconds."""
    from .objstore import list_scenes, open_store

    _check_cache()
    scenes = [scene] if scene else list_scenes(url)
    freed, count = 0, 0
    verb = "would delete" if dry_run else "deleted"
    for sc in scenes:
        store = open_store(url, sc)
        with scene_lock(store, not no_wait, lambda msg: err.print(msg, highlight=False)):
            named = store.pointers()
            for stage, key, path in store.artifacts():
                for upload, size in store.orphan_uploads(stage, key, grace):
                    freed += size
                    count += 1
                    out.print(f"{verb} {path}/{upload} (uncommitted upload, {size / 2 ** 20:.2f} MiB)", highlight=False)
                    if not dry_run:
                        store.remove_upload(stage, key, upload)
                if key in named.get(stage, set()) or not store.exists(stage, key):
                    continue
                size = store.size(stage, key)
                freed += size
                count += 1
                out.print(f"{verb} {path} ({size / 2 ** 20:.2f} MiB)", highlight=False)
                if not dry_run:
                    store.remove(stage, key)
    out.print(f"{'would free' if dry_run else 'freed'} {freed / 2 ** 20:.2f} MiB in {count} artifacts", highlight=False)


def _register_commands() -> None:
    try:
        project = load_project()
    except ProjectError:
        return  # `econsg run` says why
    for mod_name in project.commands:
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as exc:
            if exc.name and mod_name.startswith(exc.name):
                continue  # the command's module is not written yet
            raise
        mod.register(app)


_register_commands()


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
