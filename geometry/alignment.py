"""Similarity transforms between point sets (Umeyama 1991), e.g. SfM camera centres -> ingest frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """x_dst = scale * R @ x_src + t."""

    scale: float
    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3]

    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous form."""
        T = np.eye(4)
        T[:3, :3] = self.scale * self.R
        T[:3, 3] = self.t
        return T


def fit_similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity taking `src` onto `dst`.

    src, dst: [N, 3] corresponding points, N >= 3 and not collinear for a unique rotation.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"fit_similarity needs two [N>=3, 3] arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    s_c, d_c = src - mu_s, dst - mu_d
    cov = d_c.T @ s_c / len(src)
    U, S, Vt = np.linalg.svd(cov)
    # The sign fix keeps R a rotation when the best orthogonal fit would be a reflection.
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ sign @ Vt
    var_s = (s_c ** 2).sum() / len(src)
    scale = float(np.trace(np.diag(S) @ sign) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - scale * R @ mu_s
    return Similarity(scale, R, t)


def apply_similarity(sim: Similarity, points: np.ndarray) -> np.ndarray:
    """Points [..., 3] mapped by `sim`."""
    return sim.scale * np.asarray(points) @ sim.R.T + sim.t


def transform_c2w(sim: Similarity, c2w: np.ndarray) -> np.ndarray:
    """Camera poses [..., 4, 4] mapped by `sim`; the rotation part stays orthonormal."""
    out = np.array(c2w, dtype=np.float64, copy=True)
    out[..., :3, :3] = sim.R @ out[..., :3, :3]
    out[..., :3, 3] = apply_similarity(sim, out[..., :3, 3])
    return out


def fit_similarity_from_poses(c2w_src: np.ndarray, c2w_dst: np.ndarray) -> Similarity:
    """Similarity taking cameras `c2w_src` [N, 4, 4] onto `c2w_dst` [N, 4, 4], from their centres.

    Umeyama on the camera centres; when the centres are (nearly) collinear, the rotation about
    their line is unobservable from centres alone, so it is taken from the camera orientations
    (chordal mean of R_dst R_src^T) and only scale and translation come from the centres.
    """
    src_c = np.asarray(c2w_src, dtype=np.float64)[:, :3, 3]
    dst_c = np.asarray(c2w_dst, dtype=np.float64)[:, :3, 3]
    spread = np.linalg.svd(src_c - src_c.mean(0), compute_uv=False) if len(src_c) >= 2 else np.zeros(3)
    if len(src_c) >= 3 and spread[1] > 1e-3 * max(spread[0], 1e-12):
        return fit_similarity(src_c, dst_c)
    M = sum(d[:3, :3] @ s[:3, :3].T for s, d in zip(c2w_src, c2w_dst))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
    s_c = (src_c - src_c.mean(0)) @ R.T
    d_c = dst_c - dst_c.mean(0)
    denom = float((s_c ** 2).sum())
    scale = float((s_c * d_c).sum() / denom) if denom > 0 else 1.0
    return Similarity(scale, R, dst_c.mean(0) - scale * R @ src_c.mean(0))
