"""Object removal on the demo room (configs/demo.yaml) against the room rendered without the object,
measured only when the cache holds the fitted scene (else skipped, with the reason printed).

For the sofa, the bed and the table, on the demo's test views: PSNR inside the revealed region (the
object's pixels by the ground-truth labels: evaluation only) and outside it, against the synthetic
room rendered without that object (`readers.synthetic.generate(omit_classes=...)`), for today's
removal (the Gaussians whose own latent is relevant, dropped: `EditOptions(footprint=False,
cluster=False, fill=False)`) and for `apps.edit.edit_scene`'s default removal (complete selection,
inpaint, fine-tune). Edits are computed into a temporary cache, so every figure is this run's.

- `edit_hole_psnr_db`: mean over the three of the revealed-region PSNR after. Target >= 22 dB.
- `edit_hole_psnr_gain_db`: mean of after minus today's removal. Target >= 6 dB.
- `edit_outside_psnr_drop_db`: mean of (unedited scene's outside PSNR) minus (after's). Target <= 0.1 dB.
- `edit_remove_s`: the slowest of the three removals with fine-tune, seconds. Target < 60 s.
- `edit_remove_cpu_s`: the CPU time (all threads) of the slowest removal: on a shared host the
  wall time measures the others' load as much as the edit.
- `edit_hole_oracle_blur4_db`: mean revealed-region PSNR of the truth blurred by 4 px (a ceiling
  for smooth fills: no inpainting knows the hidden texture).
- `edit_<object>_hole_vs_shadowed_truth_db`: the fill against the room rendered without the object
  but with its shadow kept (`truth_with_shadow`): above the hole figure where the fill carries the
  object's shadow; `edit_<object>_shadowed_truth_db`: that shadowed truth against the truth (what a
  fill that copied every surface exactly, its shadow included, would score).
Per object, the same figures with the object's name, and the pictures (scene | today's removal |
filled | truth per test view) and their page (index.html, with the per-view PSNR table) in
outputs/<scene>/edits/remove_<object>-<hash>/ (`apps.edit.edit_folder`).

With the default removal (no `ECONSG_BENCH_EDIT_OPTIONS` or `_SET`), a fit whose report inputs the
cache holds (the config's own after `make scene`; the other seeds' fits stop at splat_semantic)
also gets outputs/<scene>/report.html rewritten with an "Object removal" section: the figures
and, per object, its test view of the largest region as scene | removed | filled | truth
(`write_report`; the report stage's own page returns the next time that stage writes it).

Environment: `ECONSG_BENCH_EDIT_CONFIG` (default configs/demo.yaml) picks the scene (its outputs go
under outputs/<its name>/); `ECONSG_BENCH_EDIT_OPTIONS="name=value,..."` overrides fields of the
removal's `EditOptions` (e.g. `residue=false,flat_seeds=false`: how the defaults are measured both
ways); an overridden run's pictures go to their own folder (the options are in its hash).

`ECONSG_BENCH_EDIT_SET="stage.param=value,..."`: `--set` overrides of the scene itself (e.g.
`scene.synthetic.seed=101` with configs/val-fixed.yaml: a validation room with the demo's furniture),
applied to every fit, removal and skip check; an overridden run's pictures get their own folder.

`ECONSG_BENCH_EDIT_SEEDS="0,1,2"`: one fit's removal figure is one draw (a last-bit change of a
kernel moved the demo's sofa by 5 dB), so the removals are measured on each of these fits of the
scene (`splat_rgb.train.seed`; each fitted first by the pipeline's runner with that override,
through splat_semantic, cached and keyed like any run) and the headline rows are over the fits:
`edit_hole_psnr_db` (and the gain, the outside drop, each object's figures) the mean over the
seeds, `edit_hole_psnr_min_db` the worst seed's mean, `edit_outside_drop_worst_db` the largest
outside drop of any object on any seed (the per-removal outside target holds when it is <= 0.1 dB),
`edit_remove_s` the slowest removal of all; per seed `edit_seed<s>_hole_psnr_db`,
`edit_seed<s>_outside_drop_worst_db` and each object's `edit_seed<s>_<object>_hole_after_db` /
`_outside_drop_db`. Unset: the cached fit of the config as it is (its default
seed), the rows as before. A fit the loop makes runs with this process's thread count: make the
fits with the thread count of `econsg run` (no `OMP_NUM_THREADS=1`), as splat_rgb's arrays were
seen to depend on it (the demo's seeds 1 and 2: another Gaussian count with one thread).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

CONFIG = Path(os.environ.get("ECONSG_BENCH_EDIT_CONFIG", "configs/demo.yaml"))
OBJECTS = ("sofa", "bed", "table")


def option_overrides(text: str | None = None) -> dict:
    """`ECONSG_BENCH_EDIT_OPTIONS` ("name=value,...") as EditOptions fields of their types; a clear
    error for an unknown name or a value of the wrong type (`semantic.edit.parse_options`, as
    `econsg edit --option` reads them)."""
    from semantic.edit import parse_options

    text = os.environ.get("ECONSG_BENCH_EDIT_OPTIONS", "") if text is None else text
    return parse_options(text.split(","), "ECONSG_BENCH_EDIT_OPTIONS")


def fit_seeds(text: str | None = None) -> list[int] | None:
    """`ECONSG_BENCH_EDIT_SEEDS` ("0,1,2") as distinct seeds in their order; None when unset or
    empty (one fit, the config's own); a clear error for anything but non-negative integers."""
    text = os.environ.get("ECONSG_BENCH_EDIT_SEEDS", "") if text is None else text
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        return None
    seeds: list[int] = []
    for item in items:
        if not item.isdigit():
            raise ValueError(f"ECONSG_BENCH_EDIT_SEEDS: expected comma-separated seeds >= 0 (e.g. 0,1,2), got {item!r}")
        if int(item) in seeds:
            raise ValueError(f"ECONSG_BENCH_EDIT_SEEDS: seed {item} is given twice")
        seeds.append(int(item))
    return seeds


def scene_overrides(text: str | None = None) -> list[str]:
    """`ECONSG_BENCH_EDIT_SET` ("stage.param=value,...") as `--set` overrides of the scene; a clear
    ValueError on an item that is not stage.param=value (the config's loader checks the rest)."""
    text = os.environ.get("ECONSG_BENCH_EDIT_SET", "") if text is None else text
    out = []
    for item in (i.strip() for i in text.split(",")):
        if not item:
            continue
        key, eq, _ = item.partition("=")
        if not eq or "." not in key or not key.strip():
            raise ValueError(f"ECONSG_BENCH_EDIT_SET: expected stage.param=value, got {item!r}")
        out.append(item)
    return out


def seed_overrides(seed: int | None, scene: list[str] | None = None) -> list[str]:
    """The `--set` overrides of one fit of the scene (`scene`: ECONSG_BENCH_EDIT_SET's, then the
    fit's seed; None: the config's own seed)."""
    base = scene_overrides() if scene is None else list(scene)
    return base + ([] if seed is None else [f"splat_rgb.train.seed={seed}"])


FIT_UNTIL = "splat_semantic"  # what measure() reads: ingest .. splat_semantic (skip_reason's stages)


def fit(config: Path, seed: int, log=print) -> None:
    """Fit the scene with `seed` through splat_semantic by the pipeline's runner (cached: a fit
    already in the cache is read back, nothing runs; its pointers are `latest.fit_seed<seed>`, so the
    config's own `latest` stays where it was)."""
    from pipeline.api import run as run_pipeline

    result = run_pipeline(config, seed_overrides(seed), until=FIT_UNTIL, variant=f"fit_seed{seed}", progress=False)
    log(f"  fit seed {seed}: {len(result.ran)} stage(s) ran, {len(result.results) - len(result.ran)} cached")


def figures(rows: dict[str, dict]) -> list[tuple[str, float, str]]:
    """The benchmark's rows of one fit: object -> figures (from `measure`)."""
    mean = lambda f: sum(f(r) for r in rows.values()) / len(rows)  # noqa: E731
    out = [
        ("edit_hole_psnr_db", mean(lambda r: r["after_hole_db"]), "dB"),
        ("edit_hole_psnr_gain_db", mean(lambda r: r["after_hole_db"] - r["before_hole_db"]), "dB"),
        ("edit_outside_psnr_drop_db", mean(lambda r: r["unedited_outside_db"] - r["after_outside_db"]), "dB"),
        ("edit_remove_s", max(r["seconds"] for r in rows.values()), "s"),
        ("edit_remove_cpu_s", max(r["cpu_s"] for r in rows.values()), "s"),
        ("edit_hole_oracle_blur4_db", mean(lambda r: r["oracle_db"]), "dB"),
    ]
    for obj, r in rows.items():
        out += [(f"edit_{obj}_hole_before_db", r["before_hole_db"], "dB"),
                (f"edit_{obj}_hole_after_db", r["after_hole_db"], "dB"),
                (f"edit_{obj}_outside_drop_db", r["unedited_outside_db"] - r["after_outside_db"], "dB"),
                (f"edit_{obj}_hole_vs_shadowed_truth_db", r["after_vs_shadowed_db"], "dB"),
                (f"edit_{obj}_shadowed_truth_db", r["shadowed_truth_db"], "dB")]
    return out


def seed_figures(per_seed: dict[int, dict[str, dict]]) -> list[tuple[str, float, str]]:
    """The rows over fits (seed -> `measure`'s rows): each row of `figures` as the mean over the
    seeds (the slowest removal: the max), `edit_hole_psnr_min_db` (the worst seed's mean),
    `edit_outside_drop_worst_db` (the largest per-object outside drop of any seed) and per seed its
    mean hole PSNR, its mean outside drop and its worst object's outside drop."""
    if not per_seed:
        raise ValueError("seed_figures: no seed was measured")
    each = {s: figures(rows) for s, rows in per_seed.items()}
    names = [n for n, _, _ in next(iter(each.values()))]
    if any([n for n, _, _ in f] != names for f in each.values()):
        raise ValueError("seed_figures: the seeds were measured on different objects")
    units = {n: u for n, _, u in next(iter(each.values()))}
    value = {s: {n: v for n, v, _ in f} for s, f in each.items()}
    out = []
    for n in names:
        vals = [value[s][n] for s in each]
        out.append((n, max(vals) if n in ("edit_remove_s", "edit_remove_cpu_s") else sum(vals) / len(vals), units[n]))
    worst = {s: max(r["unedited_outside_db"] - r["after_outside_db"] for r in rows.values())
             for s, rows in per_seed.items()}
    out += [("edit_hole_psnr_min_db", min(value[s]["edit_hole_psnr_db"] for s in each), "dB"),
            ("edit_outside_drop_worst_db", max(worst.values()), "dB"),
            ("edit_fit_seeds", float(len(each)), "")]
    for s in each:
        out += [(f"edit_seed{s}_hole_psnr_db", value[s]["edit_hole_psnr_db"], "dB"),
                (f"edit_seed{s}_outside_psnr_drop_db", value[s]["edit_outside_psnr_drop_db"], "dB"),
                (f"edit_seed{s}_outside_drop_worst_db", worst[s], "dB")]
        for obj in per_seed[s]:
            out += [(f"edit_seed{s}_{obj}_hole_after_db", value[s][f"edit_{obj}_hole_after_db"], "dB"),
                    (f"edit_seed{s}_{obj}_outside_drop_db", value[s][f"edit_{obj}_outside_drop_db"], "dB")]
    return out


def skip_reason(config: Path = CONFIG) -> str | None:
    from bench import missing_scene

    return missing_scene(config, ("ingest", "features", "assign", "splat_rgb", "autoencoder", "splat_semantic"),
                         scene_overrides())


def oracle_smooth_psnr(scene, obj: str, views: list[int], truth: dict, sigma: float = 4.0) -> float:
    """Revealed-region PSNR of the truth itself blurred by a Gaussian of `sigma` px: what a fill
    that knew the hidden surfaces' colour but not their texture would score (a ceiling for any
    smooth inpainting; the room's wallpaper dots and floor planks are finer than that)."""
    import cv2
    import numpy as np

    from semantic.edit import psnr

    cls = [str(c) for c in scene.ingest.strings("class_names")].index(obj)
    R = np.stack([np.asarray(scene.ingest["labels"][v]) == cls for v in views])
    T = np.stack([truth[v] for v in views])
    B = np.stack([cv2.GaussianBlur(truth[v], (0, 0), sigma) for v in views])
    return psnr(B, T, R)


def truth_with_shadow(scene, obj: str, views: list[int]) -> dict:
    """The room rendered without `obj` but with its shadow kept (the object invisible, still blocking
    the light): every training view shows that shadow, the truth without the object does not. Its
    PSNR against the truth in the revealed region is how much the shadow alone costs a fill that
    copied the seen surfaces exactly (an oracle of the bench: the reader is not changed, so no
    stage's key moves)."""
    from unittest import mock

    import readers.synthetic as synthetic
    from apps.edit import truth_without

    full = synthetic._scene(synthetic.build_room(scene.session.params["ingest"].synthetic.seed,
                                                 scene.session.params["ingest"].synthetic.ceiling,
                                                 scene.session.params["ingest"].synthetic.layout))
    shade = synthetic._shade

    class Occluder:  # the camera rays hit the room without the object; the shadow rays the full room
        def __init__(self, visible):
            self.visible = visible

        def __getattr__(self, name):
            return full.test_occlusions if name == "test_occlusions" else getattr(self.visible, name)

    with mock.patch.object(synthetic, "_shade", lambda sc, parts, hit: shade(Occluder(sc), parts, hit)):
        return truth_without(scene, obj, views)


def measure(config: Path = CONFIG, objects=OBJECTS, pictures: bool = True, log=print,
            overrides: dict | None = None, fit_seed: int | None = None, report: bool = False) -> dict[str, dict]:
    """object -> figures (before / after / unedited, inside / outside, seconds, counts); `overrides`:
    EditOptions fields of the removal with fill (default: none, the defaults); `fit_seed`: the
    fit of the scene with this `splat_rgb.train.seed` (default: the config's own); `report` (with
    `pictures`): rewrite the scene's report.html with the removals' section (`write_report`)."""
    import numpy as np

    from apps.edit import (edit_folder, edit_scene, removal_scores, render_scene_rgb, truth_without, view_scores,
                           write_index, write_pictures)
    from apps.query import load_scene
    from pipeline.store import Store
    from semantic.edit import EditOptions

    scene = load_scene(config, seed_overrides(fit_seed))
    score = scene.scorer("vocabulary")
    views = scene.ingest.np("test").tolist()
    unedited = {**scene.arrays, "latents": scene.latents}
    today = EditOptions(footprint=False, cluster=False, fill=False)
    overrides = dict(overrides or {})
    if overrides:
        log(f"  EditOptions overrides: {overrides}")
    out = {}
    cache = scene.session.store
    with tempfile.TemporaryDirectory() as tmp:
        scene.session.store = Store(Path(tmp), scene.session.scene)  # this run's edits, not the cache's
        for obj in objects:
            truth = truth_without(scene, obj, views)
            before = edit_scene(scene, obj, "remove", today, score=score)
            cpu0 = time.process_time()
            after = edit_scene(scene, obj, "remove", EditOptions(**overrides), score=score, log=lambda m: log(f"    {obj}: {m}"))
            cpu = time.process_time() - cpu0
            b = removal_scores(scene, before.arrays, obj, views, truth, unedited)
            oracle = oracle_smooth_psnr(scene, obj, views, truth)
            a = removal_scores(scene, after.arrays, obj, views, truth)
            shadowed = truth_with_shadow(scene, obj, views)
            a_sh = removal_scores(scene, after.arrays, obj, views, shadowed)
            cls_ = [str(c) for c in scene.ingest.strings("class_names")].index(obj)
            from semantic.edit import psnr as _psnr

            region = np.stack([np.asarray(scene.ingest["labels"][v]) == cls_ for v in views])
            shadow_cost = _psnr(np.stack([shadowed[v] for v in views]), np.stack([truth[v] for v in views]), region)
            row = {"before_hole_db": b["hole_psnr_db"], "after_hole_db": a["hole_psnr_db"],
                   "before_outside_db": b["outside_psnr_db"], "after_outside_db": a["outside_psnr_db"],
                   "unedited_outside_db": b["unedited_outside_psnr_db"], "seconds": after.seconds, "cpu_s": cpu,
                   "region_pixels": a["region_pixels"], "before_count": int(before.selected.sum()),
                   "counts": after.counts, "oracle_db": oracle, "after_vs_shadowed_db": a_sh["hole_psnr_db"],
                   "shadowed_truth_db": shadow_cost}
            out[obj] = row
            log(f"  {obj}: hole {row['before_hole_db']:.2f} -> {row['after_hole_db']:.2f} dB, outside "
                f"{row['unedited_outside_db']:.3f} (unedited) / {row['before_outside_db']:.3f} / "
                f"{row['after_outside_db']:.3f} dB, {row['seconds']:.1f} s ({cpu:.1f} s CPU); truth blurred (4 px) {oracle:.2f} dB; against the truth with the object's shadow "
                f"kept {row['after_vs_shadowed_db']:.2f} dB (that truth itself {shadow_cost:.2f} dB); "
                f"{after.summary()}")
            if pictures:
                bg = scene.ingest.attrs.get("background")
                named = {**overrides, **({} if fit_seed is None else {"fit_seed": fit_seed}),
                         **({"set": ",".join(scene_overrides())} if scene_overrides() else {})}
                folder = edit_folder(scene.session, "remove", obj, options=named or None)
                renders = {"scene": render_scene_rgb(unedited, scene.ingest, views, bg),
                           "removed": render_scene_rgb(before.arrays, scene.ingest, views, bg),
                           "filled": render_scene_rgb(after.arrays, scene.ingest, views, bg), "truth": truth}
                write_pictures(folder, views, renders)
                cls = [str(c) for c in scene.ingest.strings("class_names")].index(obj)
                regions = {v: np.asarray(scene.ingest["labels"][v]) == cls for v in views}
                page = write_index(folder, f"remove {obj!r} (python -m bench edit)", views, list(renders),
                                   [after.summary(), "removed: today's removal (the Gaussians whose own latent is "
                                    "relevant, dropped); filled: edit_scene's default removal"],
                                   view_scores(renders, regions))
                log(f"  pictures: {page}")
                shown = max(views, key=lambda v: int(regions[v].sum()))  # the view where most of it was
                row["report"] = {"object": obj, "view": shown, "hole_before_db": row["before_hole_db"],
                                 "hole_after_db": row["after_hole_db"], "seconds": row["seconds"],
                                 "outside_drop_db": row["unedited_outside_db"] - row["after_outside_db"],
                                 "images": {k: renders[k][shown] for k in renders}}
    scene.session.store = cache  # the scene's own artifacts again (the report reads them)
    if report and out and all("report" in r for r in out.values()):  # the rows carry pictures only with `pictures`
        write_report(scene, [r["report"] for r in out.values()], log)
    return out


def write_report(scene, removals: list[dict], log=print) -> Path | None:
    """outputs/<scene>/report.html again, with the removals' section (`stages.report.removal_section`),
    from the scene's latest artifacts, as the ablation driver adds its table; None (and a line
    saying why) when the report's inputs have not all been made (`econsg run CONFIG` first)."""
    from stages import report

    session = scene.session
    try:
        arts = session.stage_inputs("report")  # as the runner gives them to the report stage
    except Exception as exc:  # noqa: BLE001 — a stage not run yet: no report to extend
        log(f"  report not rewritten for this fit: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
        return None
    page = report.build_report(arts, session.params["report"], scene=session.scene, removals=removals)
    path = Path(session.outputs_dir) / "report.html"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(page, encoding="utf-8")
    tmp.replace(path)  # never a half-written page
    log(f"  report with the removals: {path}")
    return path


def run() -> list[tuple[str, float, str]]:
    seeds = fit_seeds()
    overrides = option_overrides()
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    if seeds is None:
        why = skip_reason()
        if why:
            print(f"  bench.edit: skipped: {why}", file=sys.stderr)
            return []
        print(f"  bench.edit: {CONFIG} {' '.join(scene_overrides())}", file=sys.stderr)
        # the default removal of the config's own fit: its pictures go into the scene's report too
        return figures(measure(log=log, overrides=overrides, report=not overrides and not scene_overrides()))
    if not CONFIG.is_file():
        print(f"  bench.edit: skipped: {CONFIG} does not exist (run from the repository root)", file=sys.stderr)
        return []
    per_seed = {}
    for seed in seeds:
        print(f"  bench.edit: {CONFIG} {' '.join(scene_overrides())}, fit seed {seed}", file=sys.stderr)
        fit(CONFIG, seed, log=log)
        # a fit whose report inputs exist (the config's own, after `make scene`) gets the pictures in its report
        per_seed[seed] = measure(log=log, overrides=overrides, fit_seed=seed,
                                 report=not overrides and not scene_overrides())
        log(f"  fit seed {seed}: hole {figures(per_seed[seed])[0][1]:.3f} dB")
    return seed_figures(per_seed)


if __name__ == "__main__":
    for name, value, unit in run():
        print(f"{name:34s} {value:10.3f} {unit}")
