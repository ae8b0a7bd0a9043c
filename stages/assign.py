"""CRR step e (paper §4.2 e): give each prompted mask S the label and feature of its best region P.

{S, F2D_bar, Y_bar} <- MaxIoUScore(SelectConfident(P > tau2), S). Per training view:
1. keep the regions P whose confidence exceeds tau2;
2. `match: region` (default; the paper's wording, "assign the label and feature of the high
   confidence P to the mask S with the highest IoU"): each kept P picks the mask S of its view with
   the highest IoU, and an S picked by several P takes the one of highest IoU; `match: mask`: each
   mask S takes the label and feature of the kept P of its view with the highest IoU. Either way a pair
   whose IoU is below `min_iou` (the prompter missed the object) is dropped;
3. overlaps: masks are painted from the largest to the smallest, so a small object's mask wins
   over the large surface (wall, floor) behind it; a mask paints only within `boundary_band`
   pixels of its own region P — S moves P's boundary onto the image edge (where the voxel grid is
   coarse) but cannot swallow a neighbour of similar colour (wooden table on a wooden floor);
4. pixels no kept S covers fall back (`fallback`): 'voted' = the voted label of step c and its
   region's feature (default), 'kept' = the same inside regions above tau2 and the raw VLM label
   (no feature) elsewhere, 'raw' = the raw VLM label, 'none' = unlabelled.
Outputs the refined labels Y and F2D_crr as a compact table (`features`, one row per region of
step c) with a per-pixel row index (`feature_index`, -1 = no feature), at image resolution.

`crr = False` is Table 5's 'w/o CRR' row: Y = the raw VLM argmax upsampled (nearest) to the image,
F = the raw VLM features (table rows = every feature pixel of every training view).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import non_negative, unit, one_of

VERSION = 2
INPUTS = ("ingest", "features", "vote", "prompt")


@dataclass(frozen=True)
class Params:
    tau2: float = 0.45
    """Region confidence threshold of step e (the paper's 0.6 is calibrated to its CLIP confidences;
    0.45 was chosen on validation scenes: README, "Defaults and the validation runs behind them")."""
    crr: bool = True
    """False = Table 5's 'w/o CRR': raw VLM labels and features go to training unchanged."""
    min_iou: float = 0.5
    """A mask S whose best IoU with a kept region P is below this is dropped (its pixels fall back)."""
    fallback: str = "voted"
    """Label of pixels no kept mask covers: 'voted' (step c's voted label and region feature), 'kept'
    (the same, but only inside regions above tau2; the raw VLM label elsewhere), 'raw', 'none'."""
    boundary_band: float = 0.0
    """A mask S paints only within this many pixels of its own region P (S moves P's boundary to the
    image edge, a few pixels at most; it cannot swallow a neighbour of similar colour). <= 0: no limit
    (the default, the paper's: a mask paints all of itself)."""
    match: str = "region"
    """Direction of the max-IoU matching: 'region' (each kept region P gives its label to its best mask
    S, the paper's wording; default) or 'mask' (each mask S takes its best kept region P). Validation
    runs: README."""


def upsample_labels(labels: np.ndarray, scale: int, height: int, width: int) -> np.ndarray:
    """Nearest upsampling of a feature-resolution map [fh, fw] to [height, width]."""
    rows = np.arange(height) // scale
    cols = np.arange(width) // scale
    return labels[np.ix_(rows, cols)]


def _mask_ious(S: np.ndarray, region_map: np.ndarray, first: int, count: int, area_p: np.ndarray) -> np.ndarray:
    """IoU [len(S), count] of each mask with each region of the view. S: [B, H, W] bool."""
    ious = np.zeros((len(S), count), np.float64)
    for i, m in enumerate(S):
        ids = region_map[m]
        ids = ids[ids >= first] - first
        inter = np.bincount(ids, minlength=count)[:count].astype(np.float64)
        union = float(m.sum()) + area_p - inter
        ious[i] = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    return ious


def _reach_kernel(band: float) -> np.ndarray | None:
    """Disk of radius `band` px: how far a mask S may move its own region's boundary (None: any)."""
    if band <= 0:
        return None
    r = int(np.ceil(band))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return ((yy * yy + xx * xx) <= band * band).astype(np.uint8)


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import cv2

    if params.fallback not in ("voted", "kept", "raw", "none"):
        raise StageError(f"assign.fallback: expected 'voted', 'kept', 'raw' or 'none', got {params.fallback!r}")
    if params.match not in ("mask", "region"):
        raise StageError(f"assign.match: expected 'mask' or 'region', got {params.match!r}")
    ingest, feats = inputs["ingest"], inputs["features"]
    train = [int(v) for v in ingest.np("train")]
    raw = feats["labels"]  # [N, fh, fw] i16
    scale = int(feats.attrs.get("feature_scale", 1))
    N, H, W = int(ingest["images"].shape[0]), int(ingest["images"].shape[1]), int(ingest["images"].shape[2])
    num_classes = int(feats["text_embeddings"].shape[0])
    Y = np.full((N, H, W), -1, np.int16)
    index = np.full((N, H, W), -1, np.int32)

    if not params.crr:
        F = feats["features"]  # [N, fh, fw, D]
        fh, fw, D = (int(s) for s in F.shape[1:])
        table = np.zeros((len(train) * fh * fw, D), np.float16)
        cell = upsample_labels(np.arange(fh * fw, dtype=np.int32).reshape(fh, fw), scale, H, W)
        for t, v in enumerate(ctx.progress(train, total=len(train), desc="assign (w/o CRR)")):
            Y[v] = upsample_labels(np.asarray(raw[v]), scale, H, W)
            index[v] = t * fh * fw + cell
            table[t * fh * fw:(t + 1) * fh * fw] = np.asarray(F[v]).reshape(-1, D)
        num_kept, num_masks_used = 0, 0
    else:
        vote, prompt = inputs["vote"], inputs["prompt"]
        region_map, voted, masks = vote["region_map"], vote["voted_labels"], prompt["masks"]
        region_view = vote.np("region_view")
        region_label = vote.np("region_label")
        region_conf = vote.np("region_confidence")
        region_area = vote.np("region_area").astype(np.float64)
        table = vote.np("region_features").astype(np.float16)
        kept = region_conf > params.tau2
        num_kept, num_masks_used = int(kept.sum()), 0
        for v in ctx.progress(train, total=len(train), desc="assign"):
            raw_up = upsample_labels(np.asarray(raw[v]), scale, H, W)
            rmap = np.asarray(region_map[v])
            first = int(np.searchsorted(region_view, v))
            count = int(np.searchsorted(region_view, v, side="right")) - first
            y = np.full((H, W), -1, np.int16)
            idx = np.full((H, W), -1, np.int32)
            in_kept = (rmap >= 0) & kept[np.maximum(rmap, 0)]
            if params.fallback == "raw":
                y[:] = raw_up
            elif params.fallback == "kept":
                y[:] = np.where(in_kept, np.asarray(voted[v]), raw_up)
                idx[in_kept] = rmap[in_kept]
            elif params.fallback == "voted":
                y[:] = np.asarray(voted[v])
                idx[rmap >= 0] = rmap[rmap >= 0]
            reach = _reach_kernel(params.boundary_band)
            if count:
                S = np.stack([np.asarray(masks[first + i], bool) for i in range(count)])  # [count, H, W]
                ious = _mask_ious(S, rmap, first, count, region_area[first:first + count])
                ious[:, ~kept[first:first + count]] = -1.0
                if params.match == "region":  # each kept P picks its best S; an S keeps its best picker
                    best = np.full(count, -1, np.int64)
                    score = np.full(count, -np.inf)
                    for j in np.flatnonzero(kept[first:first + count]):
                        i = int(ious[:, j].argmax())
                        if ious[i, j] > score[i]:
                            best[i], score[i] = j, ious[i, j]
                    good = (best >= 0) & (score >= params.min_iou)
                    best = np.maximum(best, 0)
                else:
                    best = ious.argmax(axis=1)
                    good = ious[np.arange(count), best] >= params.min_iou
                areas = S.reshape(count, -1).sum(axis=1)
                for i in sorted(np.flatnonzero(good), key=lambda i: -areas[i]):
                    r = first + int(best[i])
                    paint = S[i] if reach is None else S[i] & (cv2.dilate((rmap == r).astype(np.uint8), reach) > 0)
                    y[paint] = region_label[r]
                    idx[paint] = r
                num_masks_used += int(good.sum())
            Y[v], index[v] = y, idx

    out = Outputs()
    out.add("labels", Y, ("view", "y", "x"))
    out.add("feature_index", index, ("view", "y", "x"))
    out.add("features", table, ("row", "feat"))
    out.attrs.update(crr=bool(params.crr), tau2=float(params.tau2), num_kept_regions=num_kept, match=params.match,
                     num_masks_used=num_masks_used, fallback=params.fallback,
                     # `econsg show CONFIG assign labels --png`: raw VLM labels and GT beside Y
                     show_beside={"labels": ["features/labels", "ingest/labels"]})
    # how good Y is against the ground truth is evaluate's question (miou_2d_raw / miou_2d_crr)
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "tau2": unit(), "min_iou": unit(), "fallback": one_of("voted", "kept", "raw", "none"),
    "boundary_band": non_negative(), "match": one_of("mask", "region"),
}
