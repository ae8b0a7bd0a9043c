"""LERF-OVS: localisation accuracy and mIoU of open-vocabulary queries (LangSplat's protocol).

Labels, as published with LangSplat (`lerf_ovs/label/<scene>/frame_XXXXX.json`, labelme-like):

    {"info": {"name": "frame_00041.jpg", "width": W, "height": H},
     "objects": [{"category": "cookies", "bbox": [x1, y1, x2, y2],
                  "segmentation": [[x, y], [x, y], ...]}, ...]}

A category may appear in several objects of one frame: its boxes are all kept, its polygons united.
The frame's index is the number in its image name minus one (frame_00001.jpg is view 0).

Relevancy (LERF): for a positive query q and canonical negatives n_j ("object", "things", "stuff",
"texture"), relevancy = min_j softmax(10 * [sim(q), sim(n_j)])[0].

Localisation: the relevancy map is mean-filtered with a 30x30 box (OpenCV's filter2D, reflected
borders, as LangSplat), and a query is a hit when any pixel attaining the filtered maximum lies
inside (inclusive) any ground-truth box of its label. Accuracy = hits / (frame, label) pairs.

mIoU: the map is averaged with its filtered self, min-max rescaled to [-1, 1] and clipped to
[0, 1], thresholded at `mask_thresh` (LangSplat's default 0.4), majority-smoothed over a 7x7
window (LangSplat's `smooth`, here with a centred window clipped at the borders), and compared with
the union of the label's polygons; mIoU is the mean over all (frame, label) pairs. When a query has
several relevancy levels (LangSplat's three SAM scales) the level with the highest filtered peak is
used, as there.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import cv2
import numpy as np

from pipeline.stage import StageError

CANONICAL_NEGATIVES = ("object", "things", "stuff", "texture")
FILTER_SIZE = 30
SMOOTH_RADIUS = 3


@dataclass
class LerfLabel:
    """One category's ground truth in one frame."""

    boxes: np.ndarray  # [B, 4] f64 x1, y1, x2, y2 in pixels
    mask: np.ndarray  # [H, W] bool, union of the category's polygons


@dataclass
class LerfFrame:
    name: str  # image name, e.g. "frame_00041.jpg"
    index: int  # view index: the image number minus one
    height: int
    width: int
    labels: dict[str, LerfLabel] = field(default_factory=dict)


def polygon_mask(shape: tuple[int, int], polygon: Sequence, where: str = "") -> np.ndarray:
    """Fill a polygon [[x, y], ...] (or a flat [x0, y0, x1, y1, ...]) into a [H, W] bool mask."""
    pts = np.asarray(polygon, dtype=np.float64)
    if pts.ndim == 1 and pts.size % 2 == 0:
        pts = pts.reshape(-1, 2)
    if pts.ndim == 3:  # a list of rings
        return np.logical_or.reduce([polygon_mask(shape, ring, where) for ring in pts])
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
        raise StageError(f"{where}: segmentation: expected a polygon [[x, y], ...] of >= 3 points, got shape {pts.shape}")
    mask = np.zeros(shape, dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 1)
    return mask.astype(bool)


def read_lerf_frame(path: Path) -> LerfFrame:
    """Parse one `frame_XXXXX.json`."""
    try:
        data = json.loads(Path(path).read_text())
        info = data["info"]
        name, height, width = str(info["name"]), int(info["height"]), int(info["width"])
        objects = data["objects"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise StageError(f"{path}: expected LERF-OVS label JSON with info.name/width/height and objects ({e})") from None
    match = re.search(r"(\d+)", Path(name).stem)
    if match is None:
        raise StageError(f"{path}: info.name {name!r}: expected a frame number such as frame_00001.jpg")
    frame = LerfFrame(name=name, index=int(match.group(1)) - 1, height=height, width=width)
    for k, obj in enumerate(objects):
        where = f"{path}: objects[{k}]"
        try:
            category = str(obj["category"])
            box = np.asarray(obj["bbox"], dtype=np.float64).reshape(-1, 4)
            polygon = obj["segmentation"]
        except (KeyError, ValueError, TypeError) as e:
            raise StageError(f"{where}: expected category, bbox [x1, y1, x2, y2] and segmentation ({e})") from None
        mask = polygon_mask((height, width), polygon, where)
        if category in frame.labels:
            prev = frame.labels[category]
            frame.labels[category] = LerfLabel(np.concatenate([prev.boxes, box]), prev.mask | mask)
        else:
            frame.labels[category] = LerfLabel(box, mask)
    return frame


def read_lerf_labels(folder: Path | str) -> list[LerfFrame]:
    """Every `frame_*.json` of a scene's label folder, sorted by name."""
    folder = Path(folder)
    paths = sorted(folder.glob("frame_*.json"))
    if not paths:
        raise StageError(f"{folder}: expected LERF-OVS label files frame_XXXXX.json, found none")
    return [read_lerf_frame(p) for p in paths]


def relevancy_from_similarity(positive: np.ndarray,  # [...]
                              negatives: np.ndarray,  # [..., M]
                              ) -> np.ndarray:
    """LERF relevancy from similarities: positive [...], negatives [..., M] -> [...] in (0, 1)."""
    pos = np.asarray(positive, dtype=np.float64)[..., None]
    neg = np.asarray(negatives, dtype=np.float64)
    # softmax over the pair (pos, neg_j), first entry: a logistic of the scaled difference
    pair_prob = 1.0 / (1.0 + np.exp(10.0 * (neg - pos)))
    return pair_prob.min(axis=-1)


def relevancy(embeddings: np.ndarray,  # [..., D]
              positive: np.ndarray,  # [D]
              negatives: np.ndarray,  # [M, D]
              ) -> np.ndarray:
    """LERF relevancy of per-pixel embeddings for one positive query.

    embeddings: [..., D]; positive: [D]; negatives: [M, D]. Similarities are dot products, as in
    LERF / LangSplat (callers pass L2-normalised vectors for cosine similarity). Returns [...].
    """
    emb = np.asarray(embeddings, dtype=np.float64)
    return relevancy_from_similarity(emb @ np.asarray(positive, np.float64), emb @ np.asarray(negatives, np.float64).T)


def mean_filter(relevancy_map: np.ndarray,  # [H, W]
                size: int = FILTER_SIZE) -> np.ndarray:
    """The size x size box mean of a [H, W] map (OpenCV filter2D, as LangSplat)."""
    kernel = np.full((size, size), 1.0 / (size * size), dtype=np.float64)
    return cv2.filter2D(np.asarray(relevancy_map, dtype=np.float64), -1, kernel)


def _levels(relevancy_map: np.ndarray) -> np.ndarray:
    rel = np.asarray(relevancy_map, dtype=np.float64)
    if rel.ndim == 2:
        return rel[None]
    if rel.ndim != 3:
        raise ValueError(f"relevancy map: expected [H, W] or [levels, H, W], got {rel.shape}")
    return rel


def localize(relevancy_map: np.ndarray,  # [H, W] or [levels, H, W]
             size: int = FILTER_SIZE) -> np.ndarray:
    """Pixels (x, y) [P, 2] attaining the maximum of the mean-filtered map (best level if several)."""
    filtered = np.stack([mean_filter(r, size) for r in _levels(relevancy_map)])
    best = int(np.argmax(filtered.reshape(len(filtered), -1).max(axis=1)))
    ys, xs = np.nonzero(filtered[best] == filtered[best].max())
    return np.stack([xs, ys], axis=1)


def point_in_boxes(points_xy: np.ndarray,  # [P, 2] x, y
                   boxes: np.ndarray,  # [B, 4] x1, y1, x2, y2
                   ) -> bool:
    """Any point [P, 2] (x, y) inside (inclusive) any box [B, 4] given by two corners."""
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 1, 2)
    b = np.asarray(boxes, dtype=np.float64).reshape(1, -1, 4)
    lo = np.minimum(b[..., :2], b[..., 2:])
    hi = np.maximum(b[..., :2], b[..., 2:])
    return bool(np.any(np.all((pts >= lo) & (pts <= hi), axis=-1)))


def majority_smooth(mask: np.ndarray,  # [H, W] bool
                    radius: int = SMOOTH_RADIUS) -> np.ndarray:
    """Majority vote of a bool [H, W] mask over (2r+1)^2 windows clipped at the borders; ties -> 0."""
    m = np.asarray(mask, dtype=np.float64)
    k = 2 * radius + 1
    ones = cv2.boxFilter(m, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(np.ones_like(m), -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return 2.0 * ones > count + 1e-9


def query_mask(relevancy_map: np.ndarray,  # [H, W] or [levels, H, W]
               mask_thresh: float = 0.4, size: int = FILTER_SIZE) -> np.ndarray:
    """The predicted [H, W] bool mask of one query (LangSplat's mIoU protocol)."""
    levels = _levels(relevancy_map)
    smoothed = np.stack([0.5 * (mean_filter(r, size) + r) for r in levels])
    best = smoothed[int(np.argmax(smoothed.reshape(len(smoothed), -1).max(axis=1)))]
    span = best.max() - best.min()
    scaled = np.clip((best - best.min()) / (span + 1e-9) * 2.0 - 1.0, 0.0, 1.0)
    return majority_smooth(scaled > mask_thresh)


def mask_iou(pred: np.ndarray,  # [H, W] bool
             gt: np.ndarray,  # [H, W] bool
             ) -> float:
    union = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / union) if union else 0.0


@dataclass
class QueryResult:
    frame: str
    label: str
    hit: bool
    iou: float
    argmax_xy: tuple[int, int]


@dataclass
class LerfResult:
    localization_accuracy: float  # hits / queries, in [0, 1]
    miou: float  # mean IoU over queries, in [0, 1]
    queries: list[QueryResult]


RelevancySource = Mapping[int, Mapping[str, np.ndarray]] | Callable[[LerfFrame, str], np.ndarray]


def evaluate_lerf(frames: Sequence[LerfFrame], relevancy_maps: RelevancySource,
                  mask_thresh: float = 0.4) -> LerfResult:
    """Score every (frame, label) query.

    relevancy_maps: {view index: {label: [H, W] or [levels, H, W]}} or a function (frame, label) ->
    map, at the label's resolution (frame.height x frame.width).
    """
    results: list[QueryResult] = []
    for frame in frames:
        for label, gt in frame.labels.items():
            if callable(relevancy_maps):
                rel = relevancy_maps(frame, label)
            else:
                try:
                    rel = relevancy_maps[frame.index][label]
                except KeyError:
                    raise StageError(f"LERF-OVS {frame.name}: no relevancy map for view {frame.index}, label {label!r}") from None
            rel = np.asarray(rel)
            if rel.shape[-2:] != (frame.height, frame.width):
                raise StageError(f"LERF-OVS {frame.name} {label!r}: relevancy map {rel.shape[-2:]} "
                                 f"but labels are {(frame.height, frame.width)}")
            coords = localize(rel)
            results.append(QueryResult(
                frame=frame.name, label=label, hit=point_in_boxes(coords, gt.boxes),
                iou=mask_iou(query_mask(rel, mask_thresh), gt.mask),
                argmax_xy=(int(coords[0, 0]), int(coords[0, 1])),
            ))
    if not results:
        raise StageError("LERF-OVS: no labelled queries to score")
    return LerfResult(
        localization_accuracy=float(np.mean([r.hit for r in results])),
        miou=float(np.mean([r.iou for r in results])),
        queries=results,
    )
