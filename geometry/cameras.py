"""Pinhole camera helpers in the project's convention, for numpy arrays and torch tensors alike.

Frames: OpenCV camera axes (x right, y down, z forward); `c2w` is camera-to-world 4x4; `K` is 3x3
in pixels, with the centre of pixel (row v, column u) at image coordinates (u, v) exactly, so a
centred camera has cx = (W - 1) / 2. Depth is z in the camera frame (not ray length).

COLMAP uses the same camera axes but puts pixel centres at +0.5; convert only at that boundary
with `colmap_pinhole_params` / `k_from_colmap_pinhole` and `COLMAP_PIXEL_OFFSET`.

Every function takes numpy arrays or torch tensors (not mixed) and returns the same kind; torch
inputs keep their autograd graph.

    uv, z = project(points_w, K, c2w)             # [P, 2], [P]
    points_w = backproject(depth, K, c2w)         # [H, W, 3], NaN where depth is NaN
    seen = visible(points_w, K, c2w, depth, 0.05) # [P] bool: in front, inside, not occluded
"""

from __future__ import annotations

from typing import Any

import numpy as np

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP image coordinates = ours + this (COLMAP's pixel centres sit at +0.5)."""

_MIN_Z = 1e-8  # divisor floor so points at or behind the camera give finite (but masked) uv


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def _like(x: Any, ref: Any) -> Any:
    """`x` as the array kind (and, for torch, dtype/device) of `ref`."""
    if _is_torch(ref):
        import torch

        return torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
    return np.asarray(x, dtype=np.result_type(np.asarray(x).dtype, ref.dtype, np.float32))


def _stack(xs: list, axis: int) -> Any:
    if _is_torch(xs[0]):
        import torch

        return torch.stack(xs, dim=axis)
    return np.stack(xs, axis=axis)


def _inverse_rigid(c2w: Any) -> tuple[Any, Any]:
    """(R_cw, t_cw) of world-to-camera for a rigid c2w, without a general 4x4 inverse."""
    R_wc = c2w[..., :3, :3]
    t_wc = c2w[..., :3, 3]
    R_cw = R_wc.transpose(-1, -2) if _is_torch(R_wc) else np.swapaxes(R_wc, -1, -2)
    t_cw = -(R_cw @ t_wc[..., None])[..., 0]
    return R_cw, t_cw


def world_to_camera(points_w: Any, c2w: Any) -> Any:
    """Points in the camera frame.

    points_w: [..., 3] world points; c2w: [4, 4] rigid camera-to-world. Returns [..., 3].
    """
    c2w = _like(c2w, points_w)
    R_cw, t_cw = _inverse_rigid(c2w)
    return points_w @ R_cw.T + t_cw


def project(points_w: Any, K: Any, c2w: Any) -> tuple[Any, Any]:
    """Pixel coordinates and camera z of world points.

    points_w: [P, 3] (any leading dims); K: [3, 3]; c2w: [4, 4].
    Returns uv [P, 2] in our pixel convention and z [P]. uv is only meaningful where z > 0; points
    at or behind the camera get a finite uv (z floored) so callers can mask without NaNs.
    """
    K = _like(K, points_w)
    p_c = world_to_camera(points_w, c2w)
    z = p_c[..., 2]
    z_safe = z.clamp(min=_MIN_Z) if _is_torch(z) else np.maximum(z, _MIN_Z)
    u = K[0, 0] * p_c[..., 0] / z_safe + K[0, 1] * p_c[..., 1] / z_safe + K[0, 2]
    v = K[1, 1] * p_c[..., 1] / z_safe + K[1, 2]
    return _stack([u, v], -1), z


def pixel_grid(height: int, width: int, like: Any = None) -> Any:
    """uv of every pixel centre, [H, W, 2] (u = column, v = row); numpy float64 unless `like`."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    uv = np.stack([u, v], axis=-1)
    return uv if like is None else _like(uv, like)


def backproject(depth: Any, K: Any, c2w: Any) -> Any:
    """World points seen by each pixel of a z-depth map.

    depth: [H, W] z-depth (NaN where unknown: the result is NaN there too); K: [3, 3]; c2w: [4, 4].
    Returns [H, W, 3].
    """
    H, W = depth.shape[-2:]
    uv = pixel_grid(H, W, like=depth)
    K = _like(K, depth)
    c2w = _like(c2w, depth)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    p_c = _stack([x * depth, y * depth, depth], -1)
    return p_c @ c2w[:3, :3].T + c2w[:3, 3]


def visible(points_w: Any, K: Any, c2w: Any, depth_map: Any, rel_tol: float = 0.05) -> Any:
    """Which points a camera sees: in front of it, inside the image, and not occluded.

    points_w: [P, 3]; K: [3, 3]; c2w: [4, 4]; depth_map: [H, W] z-depth of the view (NaN unknown).
    A point is occluded when its z exceeds the depth at its nearest pixel by more than
    `rel_tol * depth`; a point in front of the surface counts as visible. A pixel with unknown
    depth cannot vouch for a point, so the point is not visible there. Returns bool [P].
    """
    H, W = depth_map.shape[-2:]
    uv, z = project(points_w, K, c2w)
    if _is_torch(uv):
        import torch

        uv = uv.detach()
        z = z.detach()
        col = torch.round(uv[..., 0])
        row = torch.round(uv[..., 1])
        inside = (z > 0) & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
        col_i = col.clamp(0, W - 1).long()
        row_i = row.clamp(0, H - 1).long()
        d = torch.as_tensor(depth_map, device=uv.device)[row_i, col_i].to(z.dtype)
        return inside & torch.isfinite(d) & (d > 0) & (z <= d * (1.0 + rel_tol))
    depth_map = np.asarray(depth_map)
    col = np.round(uv[..., 0])
    row = np.round(uv[..., 1])
    inside = (z > 0) & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
    col_i = np.clip(col, 0, W - 1).astype(np.int64)
    row_i = np.clip(row, 0, H - 1).astype(np.int64)
    d = depth_map[row_i, col_i]
    with np.errstate(invalid="ignore"):
        return inside & np.isfinite(d) & (d > 0) & (z <= d * (1.0 + rel_tol))


def camera_centers(c2w: Any) -> Any:
    """Camera centres in the world, [..., 3], from c2w [..., 4, 4]."""
    return c2w[..., :3, 3]


def opencv_from_opengl(c2w: Any) -> Any:
    """c2w of an OpenGL / Blender camera (x right, y up, z backward) in our OpenCV convention."""
    flip = _like(np.diag([1.0, -1.0, -1.0, 1.0]), c2w)
    return c2w @ flip


def colmap_from_c2w(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's `cam_from_world` (R [3, 3], t [3]) of a rigid c2w [4, 4] (same camera axes)."""
    R_cw, t_cw = _inverse_rigid(np.asarray(c2w, dtype=np.float64))
    return R_cw, t_cw


def c2w_from_colmap(R_cw: np.ndarray, t_cw: np.ndarray) -> np.ndarray:
    """c2w [4, 4] from COLMAP's `cam_from_world` rotation [3, 3] and translation [3]."""
    R_cw = np.asarray(R_cw, dtype=np.float64)
    c2w = np.eye(4)
    c2w[:3, :3] = R_cw.T
    c2w[:3, 3] = -R_cw.T @ np.asarray(t_cw, dtype=np.float64)
    return c2w


def colmap_pinhole_params(K: np.ndarray) -> np.ndarray:
    """COLMAP PINHOLE params [fx, fy, cx, cy] of our K [3, 3] (principal point shifted by +0.5)."""
    K = np.asarray(K, dtype=np.float64)
    if abs(K[0, 1]) > 1e-9:
        raise ValueError(f"K has skew {K[0, 1]}; COLMAP's PINHOLE model has none")
    return np.array([K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET])


def k_from_colmap_pinhole(params: np.ndarray) -> np.ndarray:
    """Our K [3, 3] from COLMAP PINHOLE params [fx, fy, cx, cy]."""
    fx, fy, cx, cy = (float(p) for p in params)
    return np.array([[fx, 0.0, cx - COLMAP_PIXEL_OFFSET], [0.0, fy, cy - COLMAP_PIXEL_OFFSET], [0.0, 0.0, 1.0]])
