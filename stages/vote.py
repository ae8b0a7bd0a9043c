"""CRR step c (paper §4.2 c): label the 3D cells, re-project them into the views, vote per region.

{P, F2D_bar, Y_bar} <- Vote-AvgPool(Project(SemanticLabel(T, F3D))).
1. Each voxel is labelled by argmax cos(F3D, T); its confidence is max softmax(cos / temperature)
   with the features stage's temperature.
2. Re-projection with an exact occlusion test: a pixel of a view takes the voxel that contains
   its own depth-lifted 3D point, so it can only see the surface it actually sees.
3. Majority vote: each pixel takes the most frequent voxel label in a (2r+1)^2 window, which
   fills pixels whose voxel got no confident feature and removes voxel-size jaggedness.
4. Regions P: connected components (8-connected) of each voted label; smaller than
   `min_region_fraction` of the image are dropped. Per region: the label, the pixel-weighted mean
   of its voxels' features (re-normalised) and its confidence = the pixel-weighted mean of its
   voxels' max-softmax confidence (so a region whose views disagree scores low).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backends.scoring import classify, unit_rows
from backends.voxels import lookup, pack, valid_depth, voxel_coords
from geometry.cameras import backproject as backproject_depth
from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import non_negative, unit, one_of

VERSION = 1
INPUTS = ("ingest", "depth", "features", "backproject")


@dataclass(frozen=True)
class Params:
    vote_radius: int = 2
    """Half-width r of the (2r+1)^2 majority-vote window, in image pixels (0 = no vote, voxel labels only)."""
    min_region_fraction: float = 0.0005
    """Regions smaller than this fraction of the image are dropped (their pixels keep the voted label)."""
    views: str = "train"
    """Views to re-project into: 'train' (what training uses) or 'all' (train and test views)."""
    region_confidence: str = "voxels"
    """Confidence of a region P: 'voxels' = pixel-weighted mean of its voxels' max-softmax; 'feature' = the
    max-softmax of the region's pooled feature (the feature step e hands on)."""


def majority_vote(labels: np.ndarray, num_classes: int, radius: int) -> np.ndarray:
    """Most frequent label >= 0 in each (2r+1)^2 window, -1 where the window has none; [H, W] i16.

    labels: [H, W] int, -1 = no vote. Ties go to the lower class index.
    """
    import cv2

    if radius <= 0:
        return labels.astype(np.int16)
    H, W = labels.shape
    best = np.full((H, W), -1, np.int16)
    best_votes = np.zeros((H, W), np.float32)
    k = 2 * radius + 1
    for c in np.unique(labels[labels >= 0]):
        votes = cv2.boxFilter((labels == c).astype(np.float32), -1, (k, k), normalize=False,
                              borderType=cv2.BORDER_CONSTANT)
        better = votes > best_votes + 0.5
        best[better] = c
        best_votes[better] = votes[better]
    return best


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import cv2

    if params.views not in ("train", "all"):
        raise StageError(f"vote.views: expected 'train' or 'all', got {params.views!r}")
    if params.vote_radius < 0:
        raise StageError(f"vote.vote_radius: expected >= 0, got {params.vote_radius}")
    ingest, depth, feats, grid = inputs["ingest"], inputs["depth"], inputs["features"], inputs["backproject"]
    K_all, c2w_all = ingest.np("K"), ingest.np("c2w")
    depth_maps, valid_maps = depth["depth"], depth["valid"]
    N, H, W = (int(s) for s in depth_maps.shape)
    text = feats.np("text_embeddings").astype(np.float32)  # [K, D]
    num_classes = int(text.shape[0])
    temperature = float(feats.attrs.get("temperature", 0.15))
    voxel_size = float(grid.attrs["voxel_size"])
    keys = grid.np("voxel_keys")  # [M] sorted
    vfeat = grid.np("voxel_features").astype(np.float32)  # [M, D]
    voxel_label, voxel_conf = classify(vfeat, text, temperature)  # [M], [M]
    views = np.sort(ingest.np("train")) if params.views == "train" else np.arange(N)
    min_area = max(1, int(round(params.min_region_fraction * H * W)))

    region_map = np.full((N, H, W), -1, np.int32)
    voted = np.full((N, H, W), -1, np.int16)
    reg_view: list[int] = []
    reg_label: list[int] = []
    reg_conf: list[float] = []
    reg_area: list[int] = []
    reg_feat: list[np.ndarray] = []
    for v in ctx.progress([int(x) for x in views], total=len(views), desc="vote"):
        d = np.asarray(depth_maps[v], np.float64)
        ok = valid_depth(d, np.asarray(valid_maps[v]))
        pix_voxel = np.full(H * W, -1, np.int64)
        if ok.any():
            pts = backproject_depth(np.where(ok, d, np.nan), K_all[v], c2w_all[v])  # [H, W, 3]
            flat = np.flatnonzero(ok)
            pix_voxel[flat] = lookup(keys, pack(voxel_coords(pts.reshape(-1, 3)[flat], voxel_size)))
        pix_voxel = pix_voxel.reshape(H, W)
        own = np.where(pix_voxel >= 0, voxel_label[np.maximum(pix_voxel, 0)], -1)
        lab = majority_vote(own, num_classes, params.vote_radius)
        voted[v] = lab
        for c in np.unique(lab[lab >= 0]):
            n, comp, stats, _ = cv2.connectedComponentsWithStats((lab == c).astype(np.uint8), connectivity=8)
            for j in range(1, n):
                if stats[j, cv2.CC_STAT_AREA] < min_area:
                    continue
                mask = comp == j
                ids = pix_voxel[mask]
                ids = ids[ids >= 0]
                if ids.size:
                    # Pixel-weighted: a voxel covering many pixels of the region counts more.
                    feat = vfeat[ids].mean(axis=0)
                    conf = float(voxel_conf[ids].mean())
                else:
                    feat, conf = text[c], 0.0
                region_map[v][mask] = len(reg_view)
                reg_view.append(v)
                reg_label.append(int(c))
                reg_conf.append(conf)
                reg_area.append(int(mask.sum()))
                reg_feat.append(feat)

    D = int(text.shape[1])
    region_features = unit_rows(np.asarray(reg_feat, np.float32).reshape(-1, D))
    if params.region_confidence == "feature" and len(reg_feat):
        reg_conf = list(classify(region_features, text, temperature)[1])
    out = Outputs()
    out.add("region_map", region_map, ("view", "y", "x"))
    out.add("voted_labels", voted, ("view", "y", "x"))
    out.add("region_view", np.asarray(reg_view, np.int32), ("region",))
    out.add("region_label", np.asarray(reg_label, np.int16), ("region",))
    out.add("region_confidence", np.asarray(reg_conf, np.float32), ("region",))
    out.add("region_area", np.asarray(reg_area, np.int32), ("region",))
    out.add("region_features", region_features.astype(np.float16), ("region", "feat"))
    out.add("voxel_labels", voxel_label, ("voxel",))
    out.add("voxel_confidence", voxel_conf, ("voxel",))
    out.attrs.update(num_regions=len(reg_view), views=params.views,
                     fraction_voted=float((voted[views] >= 0).mean()) if len(views) else 0.0)
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "vote_radius": non_negative(), "min_region_fraction": unit(), "views": one_of("train", "all"),
    "region_confidence": one_of("voxels", "feature"),
}
