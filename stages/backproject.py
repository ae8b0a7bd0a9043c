"""CRR step b (paper §4.2 b): lift the confident pixels R to 3D and average-pool them per voxel.

F3D <- AvgPool(BackProject(R, D)). Each confident feature pixel of a *training* view is lifted
with the depth sampled at its centre pixel (only valid depth) and that view's pose; the features
landing in one voxel are averaged and re-normalised. A voxel seen by many views gets one feature,
so a class confusion that occurs in a minority of views is outvoted: multi-view consistency.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backends.voxels import lift_pixels, pack, unpack, valid_depth, voxel_coords
from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import positive

VERSION = 1
INPUTS = ("ingest", "depth", "features", "confidence")


@dataclass(frozen=True)
class Params:
    voxel_size: float = 0.12
    """Edge of a 3D pooling cell in metres (scene units): about one feature pixel at the room's
    viewing distance, so each cell is reached by several views (smaller cells see fewer views and
    vote less). Step d restores the boundaries the cells blur. Validation runs: README."""


def feature_pixel_centres(height: int, width: int, scale: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows [fh], cols [fw]): the image pixel that stands for each feature pixel's block."""
    fh, fw = -(-height // scale), -(-width // scale)
    rows = np.minimum(np.arange(fh) * scale + scale // 2, height - 1)
    cols = np.minimum(np.arange(fw) * scale + scale // 2, width - 1)
    return rows, cols


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import torch

    if params.voxel_size <= 0:
        raise StageError(f"backproject.voxel_size: expected > 0 metres, got {params.voxel_size}")
    ingest, depth, feats, conf = inputs["ingest"], inputs["depth"], inputs["features"], inputs["confidence"]
    K_all, c2w_all = ingest.np("K"), ingest.np("c2w")  # [N, 3, 3], [N, 4, 4]
    train = ingest.np("train").astype(np.int64)
    depth_maps, valid_maps = depth["depth"], depth["valid"]  # [N, H, W], read per frame
    F = feats["features"]  # [N, fh, fw, D] f16, read per frame
    confident = conf["confident"]  # [N, fh, fw] bool
    N, fh, fw, D = (int(s) for s in F.shape)
    H, W = int(depth_maps.shape[1]), int(depth_maps.shape[2])
    scale = int(feats.attrs.get("feature_scale", 1))
    if -(-H // scale) != fh or -(-W // scale) != fw:
        raise StageError(f"features: {fh}x{fw} feature maps do not match {H}x{W} depth at feature_scale {scale}")
    rows, cols = feature_pixel_centres(H, W, scale)
    vv, uu = np.meshgrid(rows.astype(np.float64), cols.astype(np.float64), indexing="ij")  # [fh, fw]

    # Pass 1: voxel key of every confident, depth-valid feature pixel (small: one int64 each).
    picked: list[np.ndarray] = []
    keys: list[np.ndarray] = []
    for v in ctx.progress(train, total=len(train), desc="backproject: lift"):
        d_full = np.asarray(depth_maps[v], np.float64)
        d = d_full[np.ix_(rows, cols)]
        ok = valid_depth(d, np.asarray(valid_maps[v])[np.ix_(rows, cols)]) & np.asarray(confident[v], bool)
        flat = np.flatnonzero(ok)
        pts = lift_pixels(uu.reshape(-1)[flat], vv.reshape(-1)[flat], d.reshape(-1)[flat], K_all[v], c2w_all[v])
        picked.append(flat)
        keys.append(pack(voxel_coords(pts, params.voxel_size)))
    all_keys = np.concatenate(keys) if keys else np.zeros(0, np.int64)
    uniq, inverse = np.unique(all_keys, return_inverse=True)
    M = int(uniq.size)
    if M == 0:
        raise StageError(f"confidence: no confident, depth-valid feature pixel in any training view (confidence.tau1 = "
                         f"{conf.attrs.get('tau1', '?')}; features.temperature / temperature_rule set how confident "
                         f"the features are): nothing for step b to lift")

    # Pass 2: average-pool the features, one view in memory at a time.
    sums = torch.zeros((M, D), dtype=torch.float32)
    start = 0
    for v, flat in ctx.progress(list(zip(train, picked)), total=len(train), desc="backproject: pool"):
        f = torch.from_numpy(np.asarray(F[v]).reshape(-1, D)[flat].astype(np.float32))
        sums.index_add_(0, torch.from_numpy(inverse[start:start + flat.size]), f)
        start += flat.size
    counts = np.bincount(inverse, minlength=M).astype(np.int32)
    mean = sums / torch.from_numpy(np.maximum(counts, 1)).float()[:, None]
    mean = torch.nn.functional.normalize(mean, dim=-1)

    out = Outputs()
    out.add("voxel_coords", unpack(uniq).astype(np.int32), ("voxel", "xyz"))
    out.add("voxel_keys", uniq.astype(np.int64), ("voxel",))
    out.add("voxel_features", mean.numpy().astype(np.float16), ("voxel", "feat"))
    out.add("voxel_counts", counts, ("voxel",))
    out.attrs.update(voxel_size=float(params.voxel_size), origin=[0.0, 0.0, 0.0], num_voxels=M,
                     num_points=int(all_keys.size), train_views=int(len(train)))
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {"voxel_size": positive()}
