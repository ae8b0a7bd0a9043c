"""`make study`: the paper's claims over many procedural test scenes, with 95 % confidence intervals.

Every row (Table 5: w/o CRR, w/o step a, w/o step d, full; Table 4: d = 3 / 6 / 16 / 32 and no
autoencoder; the LangSplat-like baseline; a training-free baseline that lifts the raw 2D features onto
the Gaussians by their blending weights, no autoencoder and no field training; a depth row, the
semantic path on splat_rgb's rendered depth) runs on every scene of `configs/study.yaml` with
`scene.seed` taken from readers/synthetic.py SPLITS (test scenes unless --split validation). Rows are
`--set` overrides run through the runner (pipeline.api), so a row reruns only the stages it changes
and a second `make study` reruns nothing. Written: outputs/study.md and outputs/study.json (per-scene
values, means, 95 % t-intervals, and each claim marked holds / does not hold / undecided by the
interval of its paired per-scene difference).

`python -m apps.study simulator` measures simulator v2: raw 2D mIoU of the features alone on the
validation scenes, with every failure alone and all together (outputs/simulator.md/.json).

`python -m apps.study validate --scenes N` measures every tuned default on N validation scenes of both
configs a default applies to (`configs/study.yaml`, family seeds; `configs/val-fixed.yaml`, the fixed
room with validation seeds): CRR knobs through `assign`, the field's knobs through `evaluate`, one
knob at a time (outputs/validation.md/.json, each knob's verdict by the rule in `decide`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

from apps.ablation import KNOBS as ABLATION_KNOBS

EQUAL_BUDGET_ITERATIONS = 1300
"""Field iterations of the equal-budget row (the study's default is configs/study.yaml's 200): 200
plus the LangSplat-like row's extra train time over the full row's, divided by the full row's time
per field iteration, both measured in one run on validation seed 100 (README, "Study results")."""

KNOBS: dict[str, list[str]] = dict(ABLATION_KNOBS)
KNOBS.update({
    "latent_dim_3": ["autoencoder.latent_dim=3"],
    "training_free": ["assign.crr=false", "splat_semantic.latent_mode=lift"],
    "render_depth": ["depth.source=render"],
    # econSG given the LangSplat-like row's training budget: the field's iterations raised so that
    # autoencoder + splat_semantic time (train_s) is about that row's (EQUAL_BUDGET_ITERATIONS)
    "equal_budget": [f"splat_semantic.iterations={EQUAL_BUDGET_ITERATIONS}"],
    # the autoencoder as it was trained before autoencoder.min_steps (40 epochs whatever the rows)
    "ae_epochs_only": ["autoencoder.min_steps=0"],
})


@dataclass(frozen=True)
class Row:
    table: str
    name: str
    knobs: tuple[str, ...]


FULL = "full: econSG (CRR, d = 6)"
LANGSPLAT = "LangSplat-like (2D autoencoder, d = 3)"
AE_EPOCHS_ONLY = "full with autoencoder.min_steps = 0 (40 epochs only, the previous default)"
EQUAL_BUDGET = "econSG at the LangSplat-like row's budget (more field iterations)"
ROWS: tuple[Row, ...] = (  # in the order they run per scene: the targets' rows first, the costliest last
    Row("Tables 4, 5", FULL, ()),
    Row("Table 5", "w/o CRR", ("crr_off",)),
    Row("Table 5", "w. CRR (w/o step a)", ("crr_without_step_a",)),
    Row("Table 5", "w. CRR (w/o step d)", ("crr_without_step_d",)),
    Row("switch", AE_EPOCHS_ONLY, ("ae_epochs_only",)),
    Row("baseline", LANGSPLAT, ("langsplat_like",)),
    Row("budget", EQUAL_BUDGET, ("equal_budget",)),
    Row("baseline", "training-free lift (raw 2D features, blending weights)", ("training_free",)),
    Row("Table 4", "d = 3", ("latent_dim_3",)),
    Row("Table 4", "d = 16", ("latent_dim_16",)),
    Row("Table 4", "d = 32", ("latent_dim_32",)),
    Row("depth", "full on splat_rgb's rendered depth", ("render_depth",)),
    Row("Table 4", "no autoencoder (field at the VLM's D)", ("no_autoencoder",)),
)
METRICS = ("miou", "macc", "miou_2d_raw", "miou_2d_crr", "train_s")


@dataclass
class Cell:
    seed: int
    status: str
    message: str = ""
    values: dict = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)


def scene_overrides(seed: int) -> list[str]:
    return ["scene.synthetic.layout=family", f"scene.synthetic.seed={seed}"]


def overrides_for(row: Row) -> list[str]:
    out: list[str] = []
    for k in row.knobs:
        out += KNOBS[k]
    return out


def variant(row: Row) -> str:
    slug = "".join(c if c.isalnum() else "-" for c in row.name.lower())
    return "study-" + "-".join(p for p in slug.split("-") if p)


def interval(values: Sequence[float]) -> tuple[float, float, float]:
    """(mean, low, high) of the 95 % Student-t interval of the mean (low = high = mean for one value)."""
    vals = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    if not vals:
        return (math.nan, math.nan, math.nan)
    n = len(vals)
    mean = sum(vals) / n
    if n < 2:  # no interval from one scene
        return (mean, math.nan, math.nan)
    from scipy import stats

    sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return (mean, mean - half, mean + half)


def verdict(diffs: Sequence[float], margin: float = 0.0) -> str:
    """A claim 'a - b > margin': holds if the 95 % interval of the paired differences lies above the
    margin, does not hold if it lies below, undecided otherwise (or with fewer than 2 scenes)."""
    vals = [d for d in diffs if d is not None and not math.isnan(d)]
    if len(vals) < 2:
        return "undecided"
    _, lo, hi = interval(vals)
    if lo > margin:
        return "holds"
    if hi < margin:
        return "does not hold"
    return "undecided"


def run_cell(row: Row, seed: int, config: Path, runner, progress: bool, collect: bool = False) -> Cell:
    """Run one row on one scene (collect: only read an evaluate artifact a run left; none = 'not run')."""
    overrides = scene_overrides(seed) + overrides_for(row)
    cell = Cell(seed, "ok")
    if collect:
        try:
            ev = runner.open_latest(config, "evaluate", overrides)
        except Exception:  # noqa: BLE001 - not run yet
            return Cell(seed, "not run", "no evaluate artifact for these params yet")

        class _Done:
            results: list = []
        result = _Done()
    try:
        if not collect:
            result = runner.run(config, overrides, until="evaluate", variant=variant(row), progress=progress)
            ev = runner.open_latest(config, "evaluate", overrides)
    except Exception as exc:  # a failing row is a finding
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        cell.status = "out of memory" if "max_memory_gb" in text or "memory" in text.lower() else "failed"
        cell.message = text
        return cell
    cell.ran = [r.name for r in result.results if r.action == "ran"]
    a = ev.attrs
    timings = a.get("timings_s") or {}
    cell.values = {k: a.get(k) for k in ("miou", "macc", "miou_2d_raw", "miou_2d_crr")}
    cell.values["train_s"] = round(sum(float(timings.get(s, 0.0)) for s in ("autoencoder", "splat_semantic")), 3)
    return cell


def _col(cells: dict[str, dict[int, Cell]], row: str, metric: str, seeds: Sequence[int]) -> list[float | None]:
    out = []
    for s in seeds:
        c = cells.get(row, {}).get(s)
        v = c.values.get(metric) if c is not None and c.status == "ok" else None
        out.append(None if v is None else float(v))
    return out


def _paired(a: list, b: list) -> list[float]:
    return [x - y for x, y in zip(a, b) if x is not None and y is not None]


def _present(vals: list) -> list[float]:
    return [v for v in vals if v is not None]


def claims(cells: dict[str, dict[int, Cell]], seeds: Sequence[int]) -> list[dict]:
    """Each paper claim / issue target with its paired differences and verdict."""
    m = lambda row, metric="miou": _col(cells, row, metric, seeds)  # noqa: E731
    out = []

    def add(text, diffs, margin=0.0, extra=""):
        mean, lo, hi = interval(diffs)
        out.append({"claim": text, "verdict": verdict(diffs, margin), "mean_diff": mean, "ci": [lo, hi],
                    "margin": margin, "scenes": len(diffs), "note": extra})

    full, wo = m(FULL), m("w/o CRR")
    add("CRR lifts 2D mIoU by at least 0.10 (train views: CRR labels - raw VLM labels)",
        _paired(m(FULL, "miou_2d_crr"), m(FULL, "miou_2d_raw")), 0.10)
    add("3D novel-view mIoU >= CRR 2D mIoU (full)", _paired(full, m(FULL, "miou_2d_crr")), 0.0)
    add("Table 5: full econSG > w/o CRR (3D novel-view mIoU)", _paired(full, wo))
    (mf, lf, hf), (mw, lw, hw) = interval(full), interval(wo)
    out.append({"claim": "full econSG above w/o CRR with non-overlapping 95 % intervals",
                "verdict": "holds" if lf > hw else ("does not hold" if hf < lw else "undecided"),
                "mean_diff": mf - mw, "ci": [lf, hf], "margin": None, "scenes": len(full),
                "note": f"full [{lf:.3f}, {hf:.3f}] vs w/o CRR [{lw:.3f}, {hw:.3f}]"})
    add("Table 5: full > w/o step a", _paired(full, m("w. CRR (w/o step a)")))
    add("Table 5: full > w/o step d", _paired(full, m("w. CRR (w/o step d)")))
    add("Table 5: w/o step a > w/o CRR", _paired(m("w. CRR (w/o step a)"), wo))
    add("Table 5: w/o step d > w/o CRR", _paired(m("w. CRR (w/o step d)"), wo))
    for d in ("d = 3", "d = 16", "d = 32"):
        diffs = _paired(full, m(d))
        mean, lo, hi = interval(diffs)
        v = "holds" if diffs and len(diffs) > 1 and lo > -0.02 and hi < 0.02 else \
            ("does not hold" if diffs and len(diffs) > 1 and (lo > 0.02 or hi < -0.02) else "undecided")
        out.append({"claim": f"Table 4 plateau: d = 6 within 2 mIoU points of {d}", "verdict": v, "mean_diff": mean,
                    "ci": [lo, hi], "margin": 0.02, "scenes": len(diffs), "note": "holds = interval inside ±0.02"})
    add("econSG >= LangSplat-like (3D mIoU)", _paired(full, m(LANGSPLAT)))
    eq_s, ls_s = interval(_present(m(EQUAL_BUDGET, "train_s"))), interval(_present(m(LANGSPLAT, "train_s")))
    add("econSG at the LangSplat-like row's budget >= LangSplat-like (3D mIoU)", _paired(m(EQUAL_BUDGET), m(LANGSPLAT)),
        extra=f"train s {eq_s[0]:.1f} vs {ls_s[0]:.1f} (means over scenes)")
    add("autoencoder.min_steps 1000 > 0: full econSG above the 40-epoch autoencoder (3D mIoU)",
        _paired(full, m(AE_EPOCHS_ONLY)))
    add("econSG >= training-free lift (3D mIoU)", _paired(full, m("training-free lift (raw 2D features, blending weights)")))
    add("full on dataset depth > full on rendered depth", _paired(full, m("full on splat_rgb's rendered depth")))
    return out


def write(cells, seeds, rows, split, out_dir: Path, wall_s: float, config: Path) -> str:
    data = {"split": split, "seeds": list(seeds), "config": str(config), "wall_s": round(wall_s, 1), "rows": []}
    lines = [f"# Study over {len(seeds)} {split} scenes (seeds {', '.join(map(str, seeds))})", "",
             f"Config `{config}` with `scene.synthetic.layout=family scene.synthetic.seed=S`; wall time of this run {wall_s:.0f} s. "
             "Values are means with 95 % Student-t intervals over scenes; per-scene values follow.", "",
             "| table | row | 3D mIoU | 3D mAcc | 2D mIoU raw | 2D mIoU CRR | train s | scenes ok |",
             "|---|---|---|---|---|---|---|---|"]
    for row in rows:
        entry = {"table": row.table, "name": row.name, "overrides": overrides_for(row), "per_scene": {}, "summary": {}}
        cols = []
        for metric in METRICS:
            vals = _col(cells, row.name, metric, seeds)
            mean, lo, hi = interval([v for v in vals if v is not None])
            entry["summary"][metric] = {"mean": mean, "ci": [lo, hi]}
            fmt = "{:.3f}" if metric != "train_s" else "{:.1f}"
            n = sum(1 for v in vals if v is not None)
            if math.isnan(mean):
                cols.append("—")
            elif math.isnan(lo):
                cols.append(f"{fmt.format(mean)} (n = {n}, no interval)")
            else:
                cols.append(f"{fmt.format(mean)} [{fmt.format(lo)}, {fmt.format(hi)}]")
        for s in seeds:
            c = cells.get(row.name, {}).get(s)
            if c is not None:
                entry["per_scene"][str(s)] = asdict(c)
        ok = sum(1 for s in seeds if cells.get(row.name, {}).get(s) and cells[row.name][s].status == "ok")
        lines.append(f"| {row.table} | {row.name} | " + " | ".join(cols) + f" | {ok}/{len(seeds)} |")
        data["rows"].append(entry)
    cl = claims(cells, seeds)
    data["claims"] = cl
    lines += ["", "## Claims", "", "| claim | verdict | mean difference [95 % CI] | scenes | note |", "|---|---|---|---|---|"]
    for c in cl:
        lo, hi = c["ci"]
        if math.isnan(c["mean_diff"]):
            diff = "—"
        elif math.isnan(lo):
            diff = f"{c['mean_diff']:+.3f} (no interval)"
        else:
            diff = f"{c['mean_diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"
        lines.append(f"| {c['claim']} | **{c['verdict']}** | {diff} | {c['scenes']} | {c['note']} |")
    lines += ["", "## Per-scene 3D mIoU", "", "| row | " + " | ".join(map(str, seeds)) + " |",
              "|---|" + "---|" * len(seeds)]
    for row in rows:
        vals = _col(cells, row.name, "miou", seeds)
        lines.append(f"| {row.name} | " + " | ".join("—" if v is None else f"{v:.3f}" for v in vals) + " |")
    failed = [(r, s, c) for r, by in cells.items() for s, c in by.items() if c.status not in ("ok", "not run")]
    not_run = [(r, s) for r, by in cells.items() for s, c in by.items() if c.status == "not run"]
    if not_run:
        lines += ["", "## Cells not run (the run was stopped before them)", ""]
        for r in dict.fromkeys(r for r, _ in not_run):
            lines.append(f"- {r}: seeds {', '.join(str(s) for rr, s in not_run if rr == r)}")
    if failed:
        lines += ["", "## Cells that did not run", ""] + [f"- {r}, seed {s}: {c.status}: {c.message}" for r, s, c in failed]
    md = "\n".join(lines) + "\n"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "study.md").write_text(md, encoding="utf-8")
    (out_dir / "study.json").write_text(json.dumps(data, indent=2, default=float) + "\n", encoding="utf-8")
    return md


def run_study(config: Path, seeds: Sequence[int], rows: Sequence[Row] = ROWS, split: str = "test",
              runner=None, progress: bool = False, log=print, out_dir: Path | None = None,
              collect: bool = False) -> str:
    if runner is None:
        from pipeline import api as runner
    from pipeline.store import outputs_root

    out_dir = out_dir or outputs_root()
    t0 = time.perf_counter()
    cells: dict[str, dict[int, Cell]] = {}
    # two passes: Table 5 and the baselines over every scene first, then Table 4 and the depth row,
    # so a study cut short still has the headline claims on as many scenes as it reached
    first = [r for r in rows if r.table in ("Tables 4, 5", "Table 5", "baseline", "budget", "switch")]
    passes = [first, [r for r in rows if r not in first]]
    for group in passes:
        for s in seeds:
            for row in group:
                t = time.perf_counter()
                cell = run_cell(row, s, config, runner, progress, collect)
                cells.setdefault(row.name, {})[s] = cell
                log(f"[study] seed {s} | {row.name}: {cell.status} miou={cell.values.get('miou')} "
                    f"2d raw={cell.values.get('miou_2d_raw')} crr={cell.values.get('miou_2d_crr')} "
                    f"ran={','.join(cell.ran) or '-'} ({time.perf_counter() - t:.0f} s) {cell.message}")
            done = [x for x in seeds if x in cells.get(rows[0].name, {})]
            write(cells, done, rows, split, out_dir, time.perf_counter() - t0, config)
    return write(cells, seeds, rows, split, out_dir, time.perf_counter() - t0, config)


# ------------------------------------------------------------------------------------------------
# simulator v2 alone: raw 2D mIoU of its features, each failure alone and all together

SWITCHES_OFF = {"consistent_confusion": False, "patch_stride": 0, "modality_gap": False, "absorb_small": False,
                "open_vocabulary": "none", "per_view_weight": 0.0}
SIM_ROWS = {
    "v1 (today's simulator, defaults)": None,
    "v2: no failure (clean, feature_scale 4)": {},
    "v2: view-consistent confusions alone": {"consistent_confusion": True},
    "v2: patch features (stride 8) alone": {"patch_stride": 8},
    "v2: modality gap alone": {"modality_gap": True},
    "v2: context absorption alone": {"absorb_small": True},
    "v2: open vocabulary (ScanNet 20) alone": {"open_vocabulary": "scannet20"},
    "v2: per-view randomness (0.3 of v1) alone": {"per_view_weight": 0.3},
    "v2: all (defaults)": "defaults",
}


def simulator_table(seeds: Sequence[int], width: int = 128, height: int = 96, num_views: int = 16,
                    out_dir: Path | None = None, log=print) -> str:
    import dataclasses

    import numpy as np

    from backends.text import make_text_encoder
    from backends.vlm_simulated import SimulatedVLM, simulate_view
    from backends.vlm_simulated_v2 import ScenePlan, SimulatedVLMv2, margin_temperature, simulate_view_v2, vocabulary
    from backends.scoring import classify
    from pipeline.store import outputs_root
    from readers.synthetic import CLASS_NAMES, RoomOptions, generate
    from protocols.metrics import confusion_matrix, scores_from_confusion
    from stages.assign import upsample_labels

    def miou(gt, pred, k):
        return scores_from_confusion(*confusion_matrix(gt, pred, k)).miou

    enc = make_text_encoder("minilm", "")
    results: dict[str, list[float]] = {k: [] for k in SIM_ROWS}
    extra: dict[str, list[float]] = {"temperature": [], "top1_cos": []}
    for seed in seeds:
        sc = generate(RoomOptions(seed=seed, width=width, height=height, num_views=num_views, layout="family"))
        for name, sw in SIM_ROWS.items():
            if sw is None:
                text = enc.encode(list(CLASS_NAMES))
                feats = [simulate_view(sc.labels[v].astype(np.int64), text, v, SimulatedVLM(seed=0)) for v in range(num_views)]
                t = 0.15
            else:
                kw = {} if sw == "defaults" else dict(SWITCHES_OFF, **sw)
                vocab = kw.pop("open_vocabulary", "scannet20")
                _, embed, ks = vocabulary(list(CLASS_NAMES), vocab)
                text = enc.encode(embed)
                cfg = dataclasses.replace(SimulatedVLMv2(), **kw)
                plan = ScenePlan(cfg, text, ks, num_views)
                feats = [simulate_view_v2(sc.labels[v].astype(np.int64), plan, v) for v in range(num_views)]
                t = margin_temperature(feats[:: max(1, num_views // 4)], text)
            labs = [classify(f, text, t)[0] for f in feats]
            pred = np.stack([upsample_labels(l, 4, height, width) for l in labs])
            results[name].append(miou(sc.labels, pred, text.shape[0]))
            if sw == "defaults":
                extra["temperature"].append(t)
                cos = np.concatenate([f.reshape(-1, text.shape[1]) for f in feats]) @ text.T
                extra["top1_cos"].append(float(np.median(cos.max(axis=1))))
        log(f"[simulator] seed {seed}: " + ", ".join(f"{k.split(':')[-1].strip()} {v[-1]:.3f}" for k, v in results.items()))
    lines = [f"# Simulator v2: raw 2D mIoU of the features alone ({len(seeds)} validation scenes, seeds "
             f"{', '.join(map(str, seeds))}; {width}x{height}, {num_views} views each)", "",
             "| features | raw 2D mIoU mean [95 % CI] | per scene |", "|---|---|---|"]
    for k, v in results.items():
        mean, lo, hi = interval(v)
        lines.append(f"| {k} | {mean:.3f} [{lo:.3f}, {hi:.3f}] | " + ", ".join(f"{x:.3f}" for x in v) + " |")
    tm, tl, th = interval(extra["temperature"])
    cm, _, _ = interval(extra["top1_cos"])
    lines += ["", f"v2 defaults: temperature by the margin rule {tm:.4f} [{tl:.4f}, {th:.4f}]; median top-1 "
                  f"image-text cosine {cm:.3f}."]
    md = "\n".join(lines) + "\n"
    out_dir = out_dir or outputs_root()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "simulator.md").write_text(md, encoding="utf-8")
    (out_dir / "simulator.json").write_text(json.dumps({"seeds": list(seeds), "miou_2d_raw": results, **extra},
                                                       indent=2) + "\n", encoding="utf-8")
    return md


# ------------------------------------------------------------------------------------------------
# validation runs of the tuned defaults: one knob at a time off the default, on validation scenes of
# both configs a default applies to; CRR knobs scored through `assign`, 3D knobs through `evaluate`

VALIDATION_CONFIGS: dict[str, tuple[str, str]] = {  # name: (config, scene layout)
    "study (simulator v2, family rooms)": ("configs/study.yaml", "family"),
    "demo-like (simulator v1, the fixed room)": ("configs/val-fixed.yaml", "fixed"),
}
PAPER: dict[str, str] = {  # the paper's reading of each knob it speaks to (absent: the paper says nothing)
    "confidence.tau1": "0.45", "assign.tau2": "0.6",
    "prompt.max_box_fraction": "1.0",   # every region P is prompted
    "prompt.mask_hint": "false",        # SAM gets the box alone
    "assign.boundary_band": "0.0",      # a mask S paints all of itself
    "assign.min_iou": "0.0",            # every S takes a region
    "assign.match": "region",           # "assign ... the high confidence P to the S with the highest IoU"
    "splat_semantic.consensus_labels": "false",  # the CE is against each view's Y
    "splat_semantic.refine_geometry": "true",    # the joint loss with L_color
}
VALIDATION_GRID: dict[str, list[str]] = {  # the alternatives to each default tried (2D: through assign)
    "confidence.tau1": ["0.3", "0.6"],
    "assign.tau2": ["0.45", "0.75"],
    "backproject.voxel_size": ["0.06", "0.24"],
    "prompt.max_box_fraction": ["1.0"],
    "prompt.mask_hint": ["false"],
    "assign.boundary_band": ["0.0"],
    "assign.min_iou": ["0.0", "0.3"],
    "assign.match": ["region"],
    "assign.fallback": ["kept", "raw"],
}
CONFIG_GRID: dict[str, dict[str, list[str]]] = {  # knobs that apply to one config only
    "configs/val-fixed.yaml": {"features.temperature": ["0.05", "0.3"]},     # v1: a fixed temperature
    "configs/study.yaml": {"features.temperature_rule": ["fixed"]},          # v2: margin rule vs 0.15
}
GRID_3D: dict[str, list[str]] = {  # knobs whose effect shows only in 3D (through evaluate)
    "splat_semantic.consensus_labels": ["false"],
    "splat_semantic.refine_geometry": ["true"],
}
METRICS_3D = ("miou", "loc_acc", "relevancy_miou")


def _knob_default(key: str) -> str:
    """The code's default of `stage.field` as the config text writes it."""
    import dataclasses
    import importlib

    stage, name = key.split(".", 1)
    value = {f.name: f.default for f in dataclasses.fields(importlib.import_module(f"stages.{stage}").Params)}[name]
    return str(value).lower() if isinstance(value, bool) else str(value)


def decide(key: str, diffs_by_config: dict[str, dict[str, list[float]]]) -> str:
    """The rule every default is chosen by (README, "Defaults and the validation runs behind them").

    diffs_by_config: {config: {alternative value: paired per-scene differences, alternative minus
    default}}. Where the paper says what to do, the default must be the paper's value unless the
    departure beats it: the paired 95 % interval of (departure - paper) above zero on at least one
    config and not below zero on any. Where the paper says nothing, the default stays unless an
    alternative beats it the same way (then the one with the largest mean gain is named)."""
    paper = PAPER.get(key)
    default = _knob_default(key)
    if paper is not None and paper != default:
        d = {c: [-x for x in alts.get(paper, [])] for c, alts in diffs_by_config.items() if alts.get(paper)}
        if not d:
            return f"paper {paper}: not measured"
        wins = [c for c, v in d.items() if interval(v)[1] > 0]
        loses = [c for c, v in d.items() if interval(v)[2] < 0]
        if wins and not loses:
            return f"keep {default} (departure beats paper {paper} on {len(wins)}/{len(d)} configs)"
        return f"use paper {paper} (departure {default} does not beat it)"
    best, gain = None, 0.0
    alts = sorted({a for v in diffs_by_config.values() for a in v})
    for a in alts:
        d = {c: v[a] for c, v in diffs_by_config.items() if v.get(a)}
        if any(interval(v)[1] > 0 for v in d.values()) and not any(interval(v)[2] < 0 for v in d.values()):
            g = sum(interval(v)[0] for v in d.values()) / len(d)
            if g > gain:
                best, gain = a, g
    tag = "paper" if paper is not None else "no paper value"
    return f"change to {best}" if best else f"keep {default} ({tag}; no alternative beats it)"


def _cell(runner, config: Path, overrides: list[str], until: str) -> dict:
    from stages.evaluate import train_view_miou

    runner.run(config, overrides, until=until, variant="validate", progress=False)
    if until == "evaluate":
        a = runner.open_latest(config, "evaluate", overrides).attrs
        return {k: a.get(k) for k in METRICS_3D + ("miou_2d_crr",)}
    ingest = runner.open_latest(config, "ingest", overrides)
    feats = runner.open_latest(config, "features", overrides)
    assign = runner.open_latest(config, "assign", overrides)
    names, gt = list(feats.strings("class_names")), list(ingest.strings("class_names"))
    return {"miou_2d_crr": train_view_miou(ingest, assign["labels"], names, gt),
            "miou_2d_raw": train_view_miou(ingest, feats["labels"], names, gt, int(feats.attrs.get("feature_scale", 1)))}


def _fmt_ci(v: Sequence[float], signed: bool = False) -> str:
    m, lo, hi = interval(v)
    if math.isnan(m):
        return "—"
    f = "{:+.3f}" if signed else "{:.3f}"
    return f.format(m) + ("" if math.isnan(lo) else f" [{f.format(lo)}, {f.format(hi)}]")


def validate_knobs(seeds: Sequence[int], configs: dict[str, tuple[str, str]] | None = None, levels=("assign", "evaluate"),
                   runner=None, out_dir: Path | None = None, log=print) -> str:
    """Every setting of VALIDATION_GRID (+ CONFIG_GRID) through `assign` (train-view CRR 2D mIoU,
    stages/evaluate.py train_view_miou) and of GRID_3D through `evaluate` (novel-view mIoU, loc_acc,
    relevancy_miou), one knob at a time, on validation scenes `seeds` of every config; writes
    outputs/validation.md/.json: mean and 95 % interval per setting, the paired difference to the
    default, and each knob's verdict by `decide`."""
    if runner is None:
        from pipeline import api as runner
    from pipeline.store import outputs_root
    from readers.synthetic import split_of

    configs = configs or VALIDATION_CONFIGS
    results: dict = {}
    t0 = time.perf_counter()
    for cname, (cpath, layout) in configs.items():
        bad = [s for s in seeds if split_of(s, layout) != "validation"]
        if bad:
            raise ValueError(f"validate: seeds {bad} are not validation scenes of layout {layout!r}")
        grid = dict(VALIDATION_GRID, **CONFIG_GRID.get(cpath, {}))
        plan = []
        if "assign" in levels:
            plan += [("assign", "defaults", [])] + [("assign", f"{k}={v}", [f"{k}={v}"]) for k, vs in grid.items() for v in vs]
        if "evaluate" in levels:
            plan += [("evaluate", "defaults", [])] + [("evaluate", f"{k}={v}", [f"{k}={v}"]) for k, vs in GRID_3D.items() for v in vs]
        res = results.setdefault(cname, {"config": cpath, "layout": layout, "assign": {}, "evaluate": {}})
        for s in seeds:
            for level, name, ov in plan:
                overrides = [f"scene.synthetic.layout={layout}", f"scene.synthetic.seed={s}"] + ov
                t = time.perf_counter()
                try:
                    value = _cell(runner, Path(cpath), overrides, level)
                except Exception as exc:  # noqa: BLE001 - a failing setting is a finding
                    log(f"[validate] {cpath} seed {s} {name}: failed: {str(exc).splitlines()[0] if str(exc) else exc}")
                    value = {}
                res[level].setdefault(name, {})[str(s)] = value
                log(f"[validate] {cpath} seed {s} {level} {name}: {value} ({time.perf_counter() - t:.0f} s)")
    md = validation_markdown(results, seeds, time.perf_counter() - t0)
    out_dir = out_dir or outputs_root()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "validation.md").write_text(md, encoding="utf-8")
    (out_dir / "validation.json").write_text(json.dumps({"seeds": list(seeds), "results": results}, indent=2) + "\n")
    return md


def validation_markdown(results: dict, seeds: Sequence[int], wall_s: float) -> str:
    def vals(table, name, metric):
        return [table.get(name, {}).get(str(s), {}).get(metric) for s in seeds]

    lines = [f"# Validation runs of the tuned defaults (validation seeds {', '.join(map(str, seeds))}; {wall_s:.0f} s)", "",
             "One knob at a time off the default. Means with 95 % Student-t intervals over scenes; "
             "'minus default' is the paired per-scene difference.", ""]
    diffs: dict[str, dict[str, dict[str, list[float]]]] = {}  # knob -> config -> alt -> diffs
    for cname, res in results.items():
        for level, metric, title in (("assign", "miou_2d_crr", "train-view CRR 2D mIoU, through assign"),
                                     ("evaluate", "miou", "novel-view 3D mIoU, through evaluate")):
            table = res[level]
            if not table:
                continue
            base = vals(table, "defaults", metric)
            extra = ""
            if level == "assign":
                extra = f" Raw VLM labels: {_fmt_ci([v for v in vals(table, 'defaults', 'miou_2d_raw') if v is not None])}."
            lines += [f"## {cname}: {title} (`{res['config']}`)", "", extra.strip(), ""] if extra else \
                     [f"## {cname}: {title} (`{res['config']}`)", ""]
            cols = ["setting", "paper", metric, "minus default [95 % CI]", "per scene"]
            if level == "evaluate":
                cols[4:4] = ["loc_acc", "relevancy_miou"]
            lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            for name in table:
                v = vals(table, name, metric)
                ok = [x for x in v if x is not None]
                d = _paired(v, base)
                key, _, alt = name.partition("=")
                is_paper = "" if name == "defaults" else ("yes" if PAPER.get(key) == alt else "")
                row = [f"`{name}`" if name != "defaults" else "defaults", is_paper, _fmt_ci(ok),
                       "—" if name == "defaults" else _fmt_ci(d, signed=True),
                       ", ".join("—" if x is None else f"{x:.3f}" for x in v)]
                if level == "evaluate":
                    row[4:4] = [_fmt_ci([x for x in vals(table, name, m) if x is not None]) for m in ("loc_acc", "relevancy_miou")]
                lines.append("| " + " | ".join(row) + " |")
                if name != "defaults" and d:
                    diffs.setdefault(key, {}).setdefault(cname, {})[alt] = d
            lines.append("")
    names = list(results)
    lines += ["## Verdicts (rule: apps/study.py `decide`)", "",
              "Each cell: setting, its paired difference to the default (mean [95 % CI]) on that config's validation scenes.", "",
              "| knob | paper | default | " + " | ".join(names) + " | verdict |", "|---|---|---|" + "---|" * (len(names) + 1)]
    for key, by_config in diffs.items():
        cells = []
        for c in names:
            alts = by_config.get(c, {})
            cells.append("<br>".join(f"{a}: {_fmt_ci(d, signed=True)}" for a, d in alts.items()) or "—")
        lines.append(f"| `{key}` | {PAPER.get(key, '—')} | {_knob_default(key)} | " + " | ".join(cells)
                     + f" | {decide(key, by_config)} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    from readers.synthetic import SPLITS

    parser = argparse.ArgumentParser(prog="python -m apps.study", description=__doc__.split("\n\n")[0])
    parser.add_argument("what", nargs="?", default="study", choices=("study", "simulator", "validate"))
    parser.add_argument("--config", default="configs/study.yaml")
    parser.add_argument("--split", default="test", choices=tuple(SPLITS))
    parser.add_argument("--scenes", type=int, default=8, help="how many scenes of the split (in SPLITS order)")
    parser.add_argument("--rows", default="", help="comma-separated substrings: only matching rows (full always runs)")
    parser.add_argument("--progress", action="store_true")
    parser.add_argument("--collect", action="store_true",
                        help="run nothing: tabulate the cells earlier runs finished (the rest are 'not run')")
    parser.add_argument("--executor", default="local", choices=("local", "dask"),
                        help="dask: run every (row, scene) cell's stale stages as one Dask suite first")
    parser.add_argument("--scheduler", default=None, help="a running Dask scheduler (implies --executor dask)")
    parser.add_argument("--levels", default="assign,evaluate",
                        help="validate: 'assign' (CRR knobs, train-view 2D mIoU), 'evaluate' (3D knobs), or both")
    parser.add_argument("--only", default="", help="validate: only the configs whose path contains this")
    args = parser.parse_args(argv)
    seeds = list(SPLITS[args.split][: args.scenes])
    if args.what == "simulator":
        print(simulator_table(seeds))
        return 0
    config = Path(args.config)
    if args.what == "validate":
        levels = tuple(x.strip() for x in args.levels.split(",") if x.strip())
        chosen = {k: v for k, v in VALIDATION_CONFIGS.items() if not args.only or args.only in v[0]}
        print(validate_knobs(list(SPLITS["validation"][: args.scenes]), chosen, levels))
        return 0
    if not config.exists():
        print(f"error: --config {config} not found", file=sys.stderr)
        return 2
    rows = ROWS
    if args.rows:
        wanted = [w.strip().lower() for w in args.rows.split(",") if w.strip()]
        rows = tuple(r for r in ROWS if r.name == FULL or any(w in r.name.lower() for w in wanted))
    if (args.executor == "dask" or args.scheduler) and not args.collect:
        prerun_on_executor(config, seeds, rows, args.scheduler, progress=args.progress)
    print(run_study(config, seeds, rows, args.split, progress=args.progress, collect=args.collect))
    return 0


def prerun_on_executor(config: Path, seeds: Sequence[int], rows: Sequence[Row], scheduler: str | None,
                       progress: bool = False) -> int:
    """Every (row, scene) cell as one Dask suite (pipeline/suite.py, pipeline/executors.py): shared
    stages once, cells in parallel; the study's own pass then finds them cached. Returns failures."""
    from pipeline.executors import DaskExecutor
    from pipeline.progress import ProgressUI
    from pipeline.runner import Session
    from pipeline.suite import Suite, SuiteRow, jobs

    suite_rows = [SuiteRow(f"{row.name} / seed {seed}", scene_overrides(seed) + overrides_for(row), "evaluate",
                           None, variant(row)) for seed in seeds for row in rows]
    ex = DaskExecutor(scheduler=scheduler)
    try:
        result = ex.run(jobs(Suite(None, [config], suite_rows), lambda c, o: Session(c, o)),
                        ProgressUI(enabled=progress))
    finally:
        ex.close()
    print(result.table(), file=sys.stderr)
    return len(result.failed)


if __name__ == "__main__":
    sys.exit(main())
