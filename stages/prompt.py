"""CRR step d (paper §4.2 d): fit a box to each re-projected region P and prompt a segmenter with it.

S <- PromptSAM(FitBBox(Project(P))). The region's box, grown by `margin`, prompts the region
prompter (`grabcut` on the CPU, or `sam` from a local checkpoint) on the view's image; the mask it
returns is S, whose boundary follows the image rather than the voxel grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backends.text import checkpoint_files
from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import between, one_of

VERSION = 1
INPUTS = ("ingest", "vote")


@dataclass(frozen=True)
class Params:
    backend: str = "grabcut"
    """Region prompter: 'grabcut' (OpenCV, CPU) or 'sam' (the paper's; a local checkpoint)."""
    checkpoint: str = field(default="", metadata={"key": False})
    """Local SAM checkpoint directory (transformers layout) for backend 'sam'; its files enter the key."""
    margin: float = 0.05
    """Each box side is grown by this fraction of the box's width/height (and at least 1 pixel)."""
    iterations: int = 3
    """GrabCut iterations per box."""
    mask_hint: bool = True
    """Also hand the prompter the region P itself (GrabCut seeds its colour models with it); False = the
    box alone, as the paper prompts SAM. SAM always gets the box alone."""
    max_box_fraction: float = 0.25
    """Regions whose box covers more than this fraction of the image keep S = P (no prompt): a box that
    is the whole image carries no hint, and it is the costliest cut (a wall's whole-image cut can eat
    the objects in front of it). 1 = prompt all. Measured both ways: README, "Validation runs"."""
    enabled: bool = True
    """False = the 'w/o step d' ablation of Table 5: S = P, no prompter is run."""


def raw_inputs(params: Params) -> list[Path]:
    return checkpoint_files(params.checkpoint) if params.enabled and params.backend == "sam" else []


def region_boxes(region_map: np.ndarray, first: int, count: int, margin: float) -> np.ndarray:
    """Boxes [count, 4] int32 x0, y0, x1, y1 (exclusive) of regions first..first+count-1 of one view.

    region_map: [H, W] i32 region id or -1.
    """
    from scipy import ndimage

    H, W = region_map.shape
    local = np.where(region_map >= 0, region_map - first + 1, 0)
    boxes = np.zeros((count, 4), np.int32)
    for i, sl in enumerate(ndimage.find_objects(local, max_label=count)):
        if sl is None:
            continue
        y0, y1, x0, x1 = sl[0].start, sl[0].stop, sl[1].start, sl[1].stop
        gx = max(1, int(round(margin * (x1 - x0))))
        gy = max(1, int(round(margin * (y1 - y0))))
        boxes[i] = (max(0, x0 - gx), max(0, y0 - gy), min(W, x1 + gx), min(H, y1 + gy))
    return boxes


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    if params.margin < 0:
        raise StageError(f"prompt.margin: expected >= 0, got {params.margin}")
    ingest, vote = inputs["ingest"], inputs["vote"]
    images = ingest["images"]
    region_map = vote["region_map"]  # [N, H, W] i32
    region_view = vote.np("region_view")  # [R], views in ascending order
    R = int(region_view.size)
    N, H, W = (int(s) for s in region_map.shape)
    prompter = None
    if params.enabled:
        from backends.prompters import make_prompter

        prompter = make_prompter(params.backend, params.checkpoint, params.iterations)

    views = np.unique(region_view)
    firsts = {int(v): int(np.searchsorted(region_view, v)) for v in views}
    counts = {int(v): int((region_view == v).sum()) for v in views}
    boxes = np.zeros((R, 4), np.int32)
    for v in views:
        v = int(v)
        maps_v = np.asarray(region_map[v])
        boxes[firsts[v]:firsts[v] + counts[v]] = region_boxes(maps_v, firsts[v], counts[v], params.margin)

    def masks_per_region():
        # One view at a time: the prompter sees the image once for all its boxes.
        for v in ctx.progress([int(x) for x in views], total=len(views), desc=f"prompt ({params.backend if params.enabled else 'off'})"):
            first, count = firsts[v], counts[v]
            rmap = np.asarray(region_map[v])
            P = rmap[None] == (first + np.arange(count))[:, None, None]  # [count, H, W]
            if prompter is None:
                yield from P
                continue
            b = boxes[first:first + count]
            ask = np.flatnonzero((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) <= params.max_box_fraction * H * W)
            masks = P.copy()
            if ask.size:
                hint = P[ask] if params.mask_hint and params.backend == "grabcut" else None
                image = np.asarray(images[v])
                masks[ask] = prompter.segment(image, b[ask], hint) if hint is not None else prompter.segment(image, b[ask])
            yield from masks

    out = Outputs()
    out.add("boxes", boxes, ("region", "box"))
    out.stream("masks", (R, H, W), bool, ("region", "y", "x"), masks_per_region())
    out.attrs.update(backend=params.backend if params.enabled else "none", enabled=bool(params.enabled),
                     margin=float(params.margin), num_masks=R)
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "backend": one_of("grabcut", "sam"), "margin": between(0, 1), "iterations": between(1),
    "max_box_fraction": between(0, 1, lo_open=True),
}
