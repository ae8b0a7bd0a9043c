"""Benchmarks of the CRR stages (paper §4.2): the demo's 2D mIoU and timing, Table 5's ablation
rows, box-prompted GrabCut on the real lego views, and peak memory of the streamed features.

Rows: (name, value, unit). `python -m bench.crr` prints them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LEGO = ROOT.parent / "shared" / "data" / "lego"


def _lego_frames(folder: Path) -> list[Path]:
    meta = json.loads((folder / "transforms_train.json").read_text())
    return [folder / (f["file_path"].lstrip("./") + ".png") for f in meta["frames"]]


def lego_grabcut_ious(folder: Path = LEGO, num_views: int = 0, background: str = "black",
                      grow: float = 0.05) -> list[float]:
    """IoU with the alpha mask of box-prompted GrabCut on lego views (box = alpha's box grown by
    `grow` of its size per side; RGBA composited on `background`)."""
    from backends.prompters.grabcut import GrabCutPrompter

    prompter = GrabCutPrompter()
    frames = _lego_frames(folder)
    if num_views:
        frames = frames[:: max(1, len(frames) // num_views)][:num_views]
    ious = []
    for path in frames:
        rgba = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA)
        alpha = rgba[..., 3:].astype(np.float32) / 255.0
        bg = 255.0 if background == "white" else 0.0
        rgb = (rgba[..., :3] * alpha + bg * (1 - alpha)).round().astype(np.uint8)
        gt = alpha[..., 0] > 0.5
        ys, xs = np.nonzero(gt)
        H, W = gt.shape
        gx, gy = grow * (xs.max() + 1 - xs.min()), grow * (ys.max() + 1 - ys.min())
        box = np.array([[max(0, int(xs.min() - gx)), max(0, int(ys.min() - gy)),
                         min(W, int(np.ceil(xs.max() + 1 + gx))), min(H, int(np.ceil(ys.max() + 1 + gy)))]])
        m = prompter.segment(rgb, box)[0]
        ious.append(float((m & gt).sum() / max((m | gt).sum(), 1)))
    return ious


def _demo_chain(overrides: dict | None = None, arts: dict | None = None) -> tuple[dict, dict]:
    """Run the CRR stages on the demo in memory; reuse `arts` for stages no override touches."""
    from pipeline.stage import Context, Inputs, memory_artifact
    from stages import assign, backproject, confidence, features, prompt, vote

    order = [features, confidence, backproject, vote, prompt, assign]
    names = [m.__name__.split(".")[-1] for m in order]
    overrides = overrides or {}
    first = min([names.index(n) for n in overrides] or [len(names)])
    arts = dict(arts or {})
    times = {}
    for i, mod in enumerate(order):
        if names[i] in arts and i < first:
            continue
        p = dataclasses.replace(mod.Params(), **overrides.get(names[i], {}))
        t = time.perf_counter()
        arts[names[i]] = memory_artifact(names[i], mod.run(p, Inputs(arts), Context()))
        times[names[i]] = time.perf_counter() - t
    return arts, times


def demo_inputs() -> dict:
    """ingest (the demo config's synthetic room) and depth taken from the dataset, in memory."""
    from pipeline.stage import Context, Inputs, Outputs, memory_artifact
    from stages import ingest as ingest_stage

    ingest = memory_artifact("ingest", ingest_stage.run(ingest_stage.Params(), Inputs({}), Context()))
    d = ingest.np("depth")
    dep = Outputs()
    dep.add("depth", d, ("view", "y", "x"))
    dep.add("valid", np.isfinite(d) & (d > 0), ("view", "y", "x"))
    dep.attrs["source"] = "dataset"
    return {"ingest": ingest, "depth": memory_artifact("depth", dep)}


def _train_miou(arts: dict, stage: str) -> float:
    """mIoU of `stage`'s train-view labels against the ground truth, as evaluate scores them."""
    from stages.evaluate import train_view_miou

    ingest, feats = arts["ingest"], arts["features"]
    names, gt = feats.strings("class_names"), ingest.strings("class_names")
    scale = int(feats.attrs.get("feature_scale", 1)) if stage == "features" else 1
    return train_view_miou(ingest, arts[stage]["labels"], names, gt, scale)


def demo_rows() -> list[tuple[str, float, str]]:
    full, t = _demo_chain(arts=demo_inputs())
    a = {"miou_2d_raw": _train_miou(full, "features"), "miou_2d_crr": _train_miou(full, "assign")}
    rows = [("crr_demo_miou_2d_raw", a["miou_2d_raw"], "mIoU"), ("crr_demo_miou_2d_crr", a["miou_2d_crr"], "mIoU"),
            ("crr_demo_features_s", t["features"], "s"),
            ("crr_demo_steps_a_to_e_s", sum(v for k, v in t.items() if k != "features"), "s")]
    table5 = {"wo_crr": {"assign": {"crr": False}}, "wo_step_a": {"confidence": {"enabled": False}},
              "wo_step_d": {"prompt": {"enabled": False}}}
    for name, ov in table5.items():
        arts, _ = _demo_chain(ov, full)
        rows.append((f"crr_table5_{name}_miou_2d", _train_miou(arts, "assign"), "mIoU"))
    rows.append(("crr_table5_full_miou_2d", a["miou_2d_crr"], "mIoU"))
    return rows


def _memory_probe(num_views: int, height: int, width: int, dim: int, scale: int, folder: str) -> dict:
    """In a fresh process: features -> confidence -> backproject of a generated scene through the
    real zarr store (features streamed per frame as the runner does); peak RSS after each stage."""
    from backends.vlm_simulated import SimulatedVLM, feature_shape, simulate_view
    from pipeline.stage import Context, Inputs, Outputs
    from pipeline.store import Store
    from stages import backproject, confidence
    from stages.features import _Frames

    def peak_gib() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB (Linux)

    store = Store(Path(folder), "memory")
    rng = np.random.default_rng(0)
    # A wall at 3 m (two classes) with a panel at 2 m, cameras sliding along x: exact depth/labels.
    fx = width / 2 / np.tan(np.radians(37.5))
    K = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1.0]])
    c2w = np.repeat(np.eye(4)[None], num_views, 0)
    c2w[:, 0, 3] = np.linspace(-1.0, 1.0, num_views)

    def render(i):
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        dx, dy = (u - K[0, 2]) / fx, (v - K[1, 2]) / fx
        on_panel = (np.abs(c2w[i, 0, 3] + 2 * dx) < 0.5) & (np.abs(2 * dy) < 0.5)
        lab = np.where(on_panel, 2, (c2w[i, 0, 3] + 3 * dx >= 0).astype(int))
        return np.where(on_panel, 2.0, 3.0).astype(np.float32), lab.astype(np.int16)

    ing = Outputs()
    ing.stream("images", (num_views, height, width, 3), np.uint8, ("view", "y", "x", "rgb"),
               (np.zeros((height, width, 3), np.uint8) for _ in range(num_views)))
    ing.add("K", np.repeat(K[None], num_views, 0), ("view", "r", "c"))
    ing.add("c2w", c2w, ("view", "r", "c"))
    ing.stream("labels", (num_views, height, width), np.int16, ("view", "y", "x"), (render(i)[1] for i in range(num_views)))
    ing.add("train", np.arange(num_views), ("train_view",))
    store.write("ingest", "k", ing, {})
    dep = Outputs()
    dep.stream("depth", (num_views, height, width), np.float32, ("view", "y", "x"), (render(i)[0] for i in range(num_views)))
    dep.stream("valid", (num_views, height, width), bool, ("view", "y", "x"), (np.ones((height, width), bool) for _ in range(num_views)))
    store.write("depth", "k", dep, {})
    ingest = store.open("ingest", "k")
    labels = ingest["labels"]
    base = rng.standard_normal(dim)
    text = np.sqrt(0.4) * base / np.linalg.norm(base) + np.sqrt(0.6) * rng.standard_normal((3, dim)) / np.sqrt(dim)
    text = (text / np.linalg.norm(text, axis=1, keepdims=True)).astype(np.float32)
    sim = SimulatedVLM()
    frames = _Frames(lambda v: simulate_view(np.asarray(labels[v]).astype(np.int64), text, v, sim, scale), num_views, text, 0.1)
    fh, fw = feature_shape(height, width, scale)
    out = Outputs()
    out.stream("features", (num_views, fh, fw, dim), np.float16, ("view", "fy", "fx", "feat"), frames.iter_features(lambda it, **k: it))
    out.stream("labels", (num_views, fh, fw), np.int16, ("view", "fy", "fx"), frames.iter_small("labels"))
    out.stream("confidence", (num_views, fh, fw), np.float32, ("view", "fy", "fx"), frames.iter_small("confidence"))
    out.add("text_embeddings", text, ("class", "feat"))
    out.attrs.update(feature_scale=scale, temperature=0.1)
    t0 = time.perf_counter()
    store.write("features", "k", out, {})
    result = {"features_peak_gib": peak_gib(), "features_s": time.perf_counter() - t0}
    arts = {"ingest": ingest, "depth": store.open("depth", "k"), "features": store.open("features", "k")}
    store.write("confidence", "k", confidence.run(confidence.Params(), Inputs(arts), Context()), {})
    result["confidence_peak_gib"] = peak_gib()
    arts["confidence"] = store.open("confidence", "k")
    t0 = time.perf_counter()
    bp = backproject.run(backproject.Params(voxel_size=0.02), Inputs(arts), Context())
    store.write("backproject", "k", bp, {})
    result.update(backproject_peak_gib=peak_gib(), backproject_s=time.perf_counter() - t0,
                  num_voxels=bp.attrs["num_voxels"],
                  features_on_disk_gib=sum(f.stat().st_size for f in (Path(folder) / "memory" / "features").rglob("*") if f.is_file()) / 2**30)
    return result


def memory_rows(num_views: int = 200, height: int = 480, width: int = 640, dim: int = 512, scale: int = 4):
    with tempfile.TemporaryDirectory(prefix="econsg-crr-mem-") as folder:
        code = (f"import json, bench.crr as b; print(json.dumps(b._memory_probe({num_views}, {height}, {width}, "
                f"{dim}, {scale}, {folder!r})))")
        res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    r = json.loads(res.stdout.strip().splitlines()[-1])
    tag = f"{num_views}v_{width}x{height}_d{dim}"
    return [(f"crr_stream_{tag}_peak_rss", r["backproject_peak_gib"], "GiB"),
            (f"crr_stream_{tag}_features_peak_rss", r["features_peak_gib"], "GiB"),
            (f"crr_stream_{tag}_features_on_disk", r["features_on_disk_gib"], "GiB"),
            (f"crr_stream_{tag}_features_s", r["features_s"], "s"),
            (f"crr_stream_{tag}_backproject_s", r["backproject_s"], "s")]


def run() -> list[tuple[str, float, str]]:
    rows = demo_rows()
    if LEGO.exists():
        rows.append(("grabcut_lego_median_iou", float(np.median(lego_grabcut_ious(LEGO))), "IoU"))
    rows += memory_rows()
    return rows


if __name__ == "__main__":
    which = sys.argv[1] if len(sys.argv) > 1 else "all"
    rows = {"all": run, "demo": demo_rows, "memory": memory_rows,
            "lego": lambda: [("grabcut_lego_median_iou", float(np.median(lego_grabcut_ious(LEGO))), "IoU")]}[which]()
    for name, value, unit in rows:
        print(f"{name:48s} {value:10.4f} {unit}")
