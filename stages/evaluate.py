"""Evaluation (paper §5): how well the novel views are segmented and rendered, and what it cost.

On the test views: the global confusion matrix of the rendered labels against the ground truth
over the classes present in the ground truth, unlabelled pixels ignored (`protocols.metrics`),
giving per-class IoU / accuracy, `miou`, `macc`; `psnr` of the rendered colour. On the train
views: `miou_2d_raw` (the VLM's labels, `features`) and `miou_2d_crr` (CRR's, `assign`) against
the ground truth, the vocabulary matched to the ground truth's classes by name. From upstream
attributes: `num_gaussians`, `latent_dim`, and `timings_s`, the recorded duration of every
upstream stage (their provenance). This stage reads ground truth: it is its job. Published as `metrics.json` with
exactly DESIGN.md's keys (ratios in [0, 1]) plus `class_iou` {class name: IoU} for the classes
present. Query quality, from render's relevancy maps of every vocabulary class (`relevancy_scores`):
`loc_acc`, LERF's localisation accuracy (a query is a hit when the peak of its mean-filtered
relevancy map falls inside the queried object; the filter scaled to the view's size as LangSplat's
30 px is to its LERF-OVS frames; here the ground-truth mask stands in for LERF's
boxes), over every (test view, class present in it); `relevancy_miou`, the mean over the classes
present of the IoU of relevancy > `relevancy_threshold` with the object, accumulated over the test
views; per class in `class_loc_acc` / `class_relevancy_iou`. A metric that needs what the scene lacks (labels) is left out, never zero, and the
`metrics_absent` attribute says why.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import one_of
from semantic.colours import RELEVANCY_THRESHOLD
from protocols.metrics import confusion_matrix, psnr, scores_from_confusion

VERSION = 2
INPUTS = ("ingest", "features", "assign", "splat_rgb", "splat_semantic", "render")
READS_GROUND_TRUTH = True
PSNR_CAP_DB = 100.0
LERF_FILTER_FRACTION = 30 / math.sqrt(1264 * 832)
"""LangSplat's localisation filter side (30 px) over its LERF-OVS frames' sqrt(H W)."""
METRIC_KEYS = ("miou", "macc", "loc_acc", "relevancy_miou", "psnr", "miou_2d_raw", "miou_2d_crr", "timings_s", "num_gaussians", "latent_dim")


@dataclass(frozen=True)
class Params:
    psnr_source: str = "render"
    """"render": PSNR of render's colour against the ingest images of the test views;
    "splat_rgb": the test_psnr that splat_rgb recorded."""
    relevancy_threshold: float = RELEVANCY_THRESHOLD
    """Relevancy above which a pixel belongs to the query's mask (relevancy_miou); the threshold
    `econsg query` and `econsg view` select with, chosen on the validation scene configs/val.yaml."""
    loc_filter: float = LERF_FILTER_FRACTION
    """Side of the mean filter applied to a relevancy map before its peak is located, as a fraction
    of the view's geometric-mean side sqrt(H W), rounded to whole pixels (at least 1; 0 = no
    filter). The default is the field's protocol at our size: LangSplat's LERF-OVS localisation
    filters with a 30x30 mean on 1264x832 frames, 0.029 of their sqrt(H W) (4 px at 160x120, where
    an unscaled 30 px box would span a fifth of the view and average a small object away)."""


def _name_key(name: str) -> str:
    return " ".join(str(name).lower().replace("_", " ").split())


def prediction_to_gt_index(pred_names: list[str], gt_names: list[str]) -> np.ndarray:
    """Lookup [K] from the vocabulary's class index to the ground truth's, -1 where the predicted
    class is not a ground-truth class (its pixels then count as misses)."""
    gt_index = {_name_key(n): i for i, n in enumerate(gt_names)}
    return np.array([gt_index.get(_name_key(n), -1) for n in pred_names], dtype=np.int64)


def _fit(stack: np.ndarray, shape: tuple[int, int], interpolation: int) -> np.ndarray:
    import cv2

    if stack.shape[:2] == shape:
        return stack
    return cv2.resize(stack, (shape[1], shape[0]), interpolation=interpolation)


def confusion_on_test_views(ingest, render, pred_names: list[str], gt_names: list[str], ctx: Context):
    """Accumulate the confusion of render's labels against ingest's over the test views."""
    import cv2

    test = np.asarray(ingest["test"][...], dtype=np.int64)
    if render["labels"].shape[0] != len(test):
        raise StageError(f"render.labels: {render['labels'].shape[0]} views, but ingest has {len(test)} test views")
    lookup = prediction_to_gt_index(pred_names, gt_names)
    C = len(gt_names)
    conf = np.zeros((C, C), dtype=np.int64)
    missed = np.zeros(C, dtype=np.int64)
    for t, view in enumerate(ctx.progress(test, total=len(test), desc="confusion")):
        pred = np.asarray(render["labels"][t], dtype=np.int64)
        gt = _fit(np.asarray(ingest["labels"][int(view)], dtype=np.int16), pred.shape, cv2.INTER_NEAREST)
        valid = (pred >= 0) & (pred < len(lookup))
        pred_gt = np.where(valid, lookup[np.clip(pred, 0, len(lookup) - 1)], -1)
        c, m = confusion_matrix(gt, pred_gt, C)
        conf += c
        missed += m
    return conf, missed


def _upsample(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest upsampling of a feature-resolution label map (cell (v // s, u // s)) to `shape`."""
    if labels.shape == shape:
        return labels
    rows = np.minimum(np.arange(shape[0]) * labels.shape[0] // shape[0], labels.shape[0] - 1)
    cols = np.minimum(np.arange(shape[1]) * labels.shape[1] // shape[1], labels.shape[1] - 1)
    return labels[np.ix_(rows, cols)]


def train_view_miou(ingest, labels, pred_names: list[str], gt_names: list[str], scale: int = 1) -> float | None:
    """mIoU of a stack of train-view label maps (vocabulary indices, at image or feature
    resolution) against the ground truth, classes matched by name; None without labelled pixels."""
    train = np.asarray(ingest["train"][...], dtype=np.int64)
    lookup = prediction_to_gt_index(pred_names, gt_names)
    C = len(gt_names)
    conf = np.zeros((C, C), dtype=np.int64)
    missed = np.zeros(C, dtype=np.int64)
    for v in train:
        gt = np.asarray(ingest["labels"][int(v)], dtype=np.int64)
        pred = _upsample(np.asarray(labels[int(v)], dtype=np.int64), gt.shape)
        valid = (pred >= 0) & (pred < len(lookup))
        pred_gt = np.where(valid, lookup[np.clip(pred, 0, len(lookup) - 1)], -1)
        c, m = confusion_matrix(gt, pred_gt, C)
        conf += c
        missed += m
    if conf.sum() + missed.sum() == 0:
        return None
    return float(scores_from_confusion(conf, missed).miou)


def psnr_on_test_views(ingest, render) -> tuple[float, np.ndarray]:
    """Mean over test views of per-view PSNR (each capped at PSNR_CAP_DB), and the per-view values."""
    import cv2

    test = np.asarray(ingest["test"][...], dtype=np.int64)
    if render["rgb"].shape[0] != len(test):
        raise StageError(f"render.rgb: {render['rgb'].shape[0]} views, but ingest has {len(test)} test views")
    values = []
    for t, view in enumerate(test):
        rendered = np.asarray(render["rgb"][t])
        reference = _fit(np.asarray(ingest["images"][int(view)]), rendered.shape[:2], cv2.INTER_AREA)
        # an identical view has infinite PSNR, which JSON cannot hold: cap it
        values.append(min(psnr(rendered, reference), PSNR_CAP_DB))
    values = np.asarray(values, dtype=np.float64)
    return float(np.mean(values)), values


def filter_side(fraction: float, shape: tuple[int, ...]) -> int:
    """The mean filter's side in pixels for a view of `shape` (..., H, W): `fraction` of sqrt(H W)."""
    return max(1, int(round(fraction * math.sqrt(shape[-2] * shape[-1]))))


def peak_in_object(relevancy: np.ndarray, obj: np.ndarray, filter_px: int) -> bool:
    """LERF's localisation trial: does the peak of the mean-filtered relevancy [H, W] (first in
    raster order on ties) fall inside the object's mask [H, W] bool?"""
    import cv2

    smooth = cv2.blur(relevancy, (filter_px, filter_px), borderType=cv2.BORDER_REPLICATE) if filter_px > 1 else relevancy
    return bool(obj.flat[int(np.argmax(smooth))])


def relevancy_scores(ingest, render, pred_names: list[str], gt_names: list[str], threshold: float,
                     filter_fraction: float) -> dict[str, Any]:
    """loc_acc and relevancy_miou (see the module docstring) with their per-class values, over the
    vocabulary classes that are ground-truth classes present in the test views."""
    import cv2

    test = np.asarray(ingest["test"][...], dtype=np.int64)
    rel_all = render["relevancy"]
    if rel_all.shape[0] != len(test) or rel_all.shape[1] != len(pred_names):
        raise StageError(f"render.relevancy: shape {tuple(rel_all.shape)}, expected ({len(test)} test views, "
                         f"{len(pred_names)} classes, H, W)")
    lookup = prediction_to_gt_index(pred_names, gt_names)
    filter_px = filter_side(filter_fraction, tuple(rel_all.shape))
    hits, tries = np.zeros(len(pred_names), np.int64), np.zeros(len(pred_names), np.int64)
    inter, union = np.zeros(len(pred_names), np.int64), np.zeros(len(pred_names), np.int64)
    for t, view in enumerate(test):
        rel = np.asarray(rel_all[t], np.float32)  # [C, H, W]
        gt = _fit(np.asarray(ingest["labels"][int(view)], dtype=np.int16), rel.shape[1:], cv2.INTER_NEAREST)
        labelled = gt >= 0
        for c, g in enumerate(lookup):
            if g < 0:
                continue
            obj = gt == g
            above = (rel[c] > threshold) & labelled
            if obj.any():
                tries[c] += 1
                hits[c] += peak_in_object(rel[c], obj, filter_px)
            inter[c] += int((above & obj).sum())
            union[c] += int((above | obj).sum())
    present = tries > 0
    if not present.any():
        return {}
    iou = inter / np.maximum(union, 1)
    return {"loc_acc": float(hits.sum() / tries.sum()), "relevancy_miou": float(iou[present].mean()),
            "class_loc_acc": {pred_names[c]: float(hits[c] / tries[c]) for c in np.flatnonzero(present)},
            "class_relevancy_iou": {pred_names[c]: float(iou[c]) for c in np.flatnonzero(present)},
            "loc_filter_px": filter_px}


def timings(inputs: Inputs) -> dict[str, float]:
    """The recorded duration (seconds) of every upstream stage, ancestors included."""
    out = {}
    for name, attrs in inputs.provenance().items():
        d = attrs.get("duration_s")
        if d is not None:
            out[name] = round(float(d), 3)
    return out


def _has_labels(ingest) -> bool:
    if not bool(ingest.attrs.get("has_labels", True)):
        return False
    test = np.asarray(ingest["test"][...], dtype=np.int64)
    return any(bool((np.asarray(ingest["labels"][int(v)]) >= 0).any()) for v in test)


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    if params.psnr_source not in ("render", "splat_rgb"):
        raise StageError(f"evaluate.psnr_source: expected 'render' or 'splat_rgb', got {params.psnr_source!r}")
    ingest, features, assign, splat_rgb, splat_sem, render = (inputs[s] for s in INPUTS)
    gt_names = ingest.strings("class_names")
    pred_names = features.strings("class_names") if "class_names" in features else gt_names
    out = Outputs()
    metrics: dict[str, Any] = {}
    absent: dict[str, str] = {}

    if _has_labels(ingest):
        conf, missed = confusion_on_test_views(ingest, render, pred_names, gt_names, ctx)
        scores = scores_from_confusion(conf, missed)
        metrics["miou"] = scores.miou
        metrics["macc"] = scores.macc
        metrics["class_iou"] = {gt_names[c]: float(scores.class_iou[c]) for c in np.flatnonzero(scores.present)}
        out.add("confusion", conf, ("class", "pred_class"))
        out.add("unpredicted", missed, ("class",))
        out.add("class_iou", scores.class_iou.astype(np.float32), ("class",))
        out.add("class_acc", scores.class_acc.astype(np.float32), ("class",))
        out.add("class_names", np.asarray(gt_names, dtype=object), ("class",))
        out.attrs["class_acc"] = {gt_names[c]: float(scores.class_acc[c]) for c in np.flatnonzero(scores.present)}
        out.attrs["pixel_acc"] = scores.pixel_acc
        if not (0.0 <= params.loc_filter < 1.0):
            raise StageError(f"evaluate.loc_filter: expected a fraction of the view's size in [0, 1), got {params.loc_filter}")
        if "relevancy" in render:
            rs = relevancy_scores(ingest, render, pred_names, gt_names, params.relevancy_threshold, params.loc_filter)
            if rs:
                metrics["loc_acc"], metrics["relevancy_miou"] = rs["loc_acc"], rs["relevancy_miou"]
                out.attrs["loc_filter_px"] = rs["loc_filter_px"]
                out.attrs["class_loc_acc"], out.attrs["class_relevancy_iou"] = rs["class_loc_acc"], rs["class_relevancy_iou"]
                metrics["class_relevancy_iou"] = rs["class_relevancy_iou"]
            else:
                absent["loc_acc"] = absent["relevancy_miou"] = "no vocabulary class is a ground-truth class of the test views"
        else:
            absent["loc_acc"] = absent["relevancy_miou"] = "render holds no relevancy maps"
    else:
        for k in ("miou", "macc", "class_iou", "loc_acc", "relevancy_miou"):
            absent[k] = "ingest has no ground-truth labels on the test views"

    if params.psnr_source == "render":
        metrics["psnr"], per_view = psnr_on_test_views(ingest, render)
        out.add("view_psnr", per_view.astype(np.float32), ("test_view",))
    elif splat_rgb.attrs.get("test_psnr") is not None:
        metrics["psnr"] = float(splat_rgb.attrs["test_psnr"])
    else:
        absent["psnr"] = "splat_rgb recorded no test_psnr"

    has_train_labels = bool(ingest.attrs.get("has_labels", False)) and len(ingest.np("train")) > 0
    for k, labels, scale in (("miou_2d_raw", features["labels"], int(features.attrs.get("feature_scale", 1))),
                             ("miou_2d_crr", assign["labels"], 1)):
        value = train_view_miou(ingest, labels, pred_names, gt_names, scale) if has_train_labels else None
        if value is not None:
            metrics[k] = value
        else:
            absent[k] = "no ground-truth labels on the train views"

    if "latents" in splat_sem:
        metrics["num_gaussians"] = int(splat_sem["latents"].shape[0])
        metrics["latent_dim"] = int(splat_sem.attrs.get("latent_dim", splat_sem["latents"].shape[1]))
    else:
        metrics["num_gaussians"] = int(splat_rgb.attrs.get("num_gaussians", splat_rgb["means"].shape[0]))
        metrics["latent_dim"] = int(splat_sem.attrs["latent_dim"])
    metrics["timings_s"] = timings(inputs)

    for k, v in metrics.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise StageError(f"evaluate: metric {k} is {v}; expected a finite number")
    out.attrs.update({k: v for k, v in metrics.items() if k not in ("class_iou", "class_relevancy_iou")})
    out.attrs["metrics_absent"] = absent
    out.attrs["render_ms"] = render.attrs.get("render_ms")
    payload = {k: metrics[k] for k in (*METRIC_KEYS, "class_iou", "class_relevancy_iou") if k in metrics}
    out.files["metrics.json"] = (json.dumps(payload, indent=2, sort_keys=True) + "\n").encode()
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {"psnr_source": one_of("render", "splat_rgb")}
