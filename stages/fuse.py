"""Multi-view feature fusion (paper §4.3): the 3D contextual space M.

For each SfM point, f3D_p = mean of the CRR features (`assign`) of every train-view pixel that sees
it: its track observations, plus every train view where it projects in bounds and its depth agrees
with that view's depth map (an occlusion test). Labels are the majority CRR label of the same
pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import positive

VERSION = 1
INPUTS = ("ingest", "sfm", "depth", "features", "assign")


@dataclass(frozen=True)
class Params:
    depth_tolerance: float = 0.05
    """Relative depth tolerance of the occlusion test: a point at camera depth z is seen by a pixel of
    depth d when |z - d| <= depth_tolerance * d."""
    use_projection: bool = True
    """Also count train views where the point projects in bounds and passes the occlusion test, not
    only its SfM track observations."""
    normalize: bool = True
    """L2-normalise each mean (as `backproject` does); cosine-based losses are unaffected, the L2 of
    the autoencoder then sees features of the same scale as T."""


def _pixel(xy: np.ndarray) -> np.ndarray:
    from geometry.cameras import pixel_of

    return pixel_of(xy)


def view_observations(points: np.ndarray,  # [P, 3] world
                      c2w: np.ndarray,  # [4, 4]
                      K: np.ndarray,  # [3, 3]
                      depth: np.ndarray,  # [H, W] metres, NaN unknown
                      valid: np.ndarray,  # [H, W] bool
                      tolerance: float,
                      ) -> tuple[np.ndarray, np.ndarray]:  # point ids [n], flat pixel ids [n]
    """Points of one view that project in bounds and lie on its depth surface (geometry.observed)."""
    from geometry.cameras import observed

    return observed(points, K, c2w, depth, valid, tolerance, two_sided=True)


class FeatureFusion:
    """Running per-point sums of CRR features and label votes, one view at a time."""

    def __init__(self, num_points: int, table: np.ndarray,  # [rows, D] CRR features
                 num_classes: int):
        import torch

        self.table = torch.from_numpy(np.asarray(table, np.float32))
        self.num_classes = max(int(num_classes), 1)
        self.sums = torch.zeros(num_points, self.table.shape[1])
        self.counts = np.zeros(num_points, np.int64)
        self.votes = np.zeros(num_points * self.num_classes, np.int64)

    def add(self, point_ids: np.ndarray,  # [n] points seen in this view
            rows: np.ndarray,  # [n] feature row of the pixel that sees each, -1 none
            labels: np.ndarray,  # [n] CRR label of that pixel, -1 none
            ) -> None:
        import torch

        P, C = len(self.counts), self.num_classes
        has = rows >= 0
        self.sums.index_add_(0, torch.from_numpy(point_ids[has]), self.table[torch.from_numpy(rows[has])])
        self.counts += np.bincount(point_ids[has], minlength=P)
        lab = labels.astype(np.int64)
        ok = (lab >= 0) & (lab < C)
        self.votes += np.bincount(point_ids[ok] * C + lab[ok], minlength=P * C)

    def result(self, normalize: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """M [P, D] f32 (0 where unseen), majority labels [P] i16 (-1 unseen), counts [P] i32."""
        import torch

        M = (self.sums / torch.from_numpy(np.maximum(self.counts, 1)).float()[:, None]).numpy()
        if normalize:
            M = M / np.maximum(np.linalg.norm(M, axis=1, keepdims=True), 1e-12)
        votes = self.votes.reshape(len(self.counts), self.num_classes)
        labels = np.where(votes.sum(1) > 0, votes.argmax(1), -1).astype(np.int16)
        return M.astype(np.float32), labels, self.counts.astype(np.int32)


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    ingest, sfm, depth, features, assign = (inputs[s] for s in INPUTS)
    points = np.asarray(sfm["points"][...], np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise StageError(f"sfm.points: expected a non-empty (point, 3) array, got {points.shape}")
    track_ptr = np.asarray(sfm["track_ptr"][...], np.int64)
    track_view = np.asarray(sfm["track_view"][...], np.int64)
    track_xy = np.asarray(sfm["track_xy"][...], np.float64)
    if len(track_ptr) != len(points) + 1:
        raise StageError(f"sfm.track_ptr: expected {len(points) + 1} entries (points + 1), got {len(track_ptr)}")
    table = np.asarray(assign["features"][...])
    num_classes = int(features["text_embeddings"].shape[0])
    W, H = int(ingest.attrs["width"]), int(ingest.attrs["height"])
    track_point = np.repeat(np.arange(len(points)), np.diff(track_ptr))
    track_pix = _pixel(track_xy)
    fusion = FeatureFusion(len(points), table, num_classes)
    for view in ctx.progress(np.asarray(ingest["train"][...], np.int64).tolist(), desc="fuse: views"):
        on = track_view == view
        t_pid, t_px = track_point[on], track_pix[on]
        inb = (t_px[:, 0] >= 0) & (t_px[:, 0] < W) & (t_px[:, 1] >= 0) & (t_px[:, 1] < H)
        pid, pix = t_pid[inb], t_px[inb, 1] * W + t_px[inb, 0]
        if params.use_projection:
            p_pid, p_pix = view_observations(points, np.asarray(ingest["c2w"][view], np.float64),
                                             np.asarray(ingest["K"][view], np.float64),
                                             np.asarray(depth["depth"][view], np.float32),
                                             np.asarray(depth["valid"][view], bool), params.depth_tolerance)
            # A point seen through its track in this view is counted once, at its track pixel.
            fresh = ~np.isin(p_pid, pid)
            pid, pix = np.concatenate([pid, p_pid[fresh]]), np.concatenate([pix, p_pix[fresh]])
        rows = np.asarray(assign["feature_index"][view], np.int64).reshape(-1)[pix]
        labels = np.asarray(assign["labels"][view], np.int16).reshape(-1)[pix]
        fusion.add(pid, rows, labels)
    M, labels, counts = fusion.result(params.normalize)
    observed = counts > 0
    out = Outputs()
    out.add("features", M, ("point", "feat"))
    out.add("labels", labels, ("point",))
    out.add("observed", observed, ("point",))
    out.add("counts", counts, ("point",))
    out.attrs.update(num_observed=int(observed.sum()), num_points=int(len(points)),
                     mean_observations=float(counts[observed].mean()) if observed.any() else 0.0)
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {"depth_tolerance": positive()}
