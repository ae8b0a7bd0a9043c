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


def lift(u: Any, v: Any, depth: Any, K: Any, c2w: Any) -> Any:
    """World points of pixels (u = column, v = row) at z-depth `depth` (any matching shapes,
    numpy or torch; K [3, 3] with skew, c2w [4, 4]) -> [..., 3]. The one pixel-lifting function."""
    K = _like(K, depth)
    c2w = _like(c2w, depth)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    p_c = _stack([x * depth, y * depth, depth], -1)
    return p_c @ c2w[:3, :3].T + c2w[:3, 3]


def backproject(depth: Any, K: Any, c2w: Any) -> Any:
    """World points seen by each pixel of a z-depth map.

    depth: [H, W] z-depth (NaN where unknown: the result is NaN there too); K: [3, 3]; c2w: [4, 4].
    Returns [H, W, 3].
    """
    H, W = depth.shape[-2:]
    uv = pixel_grid(H, W, like=depth)
    return lift(uv[..., 0], uv[..., 1], depth, K, c2w)


def pixel_of(uv: np.ndarray) -> np.ndarray:
    """Image coordinates -> integer pixel (pixel centres at integers, as OpenCV)."""
    return np.floor(np.asarray(uv) + 0.5).astype(np.int64)


def observed(points_w: np.ndarray, K: np.ndarray, c2w: np.ndarray, depth_map: np.ndarray,
             valid: np.ndarray | None = None, rel_tol: float = 0.05,
             two_sided: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The one occlusion test: which points a view observes, and at which pixel.

    A point is observed when it is in front of the camera, projects inside the image, its pixel
    has a known depth d (finite, > 0, and `valid` there), and its z agrees with d: |z - d| <=
    rel_tol * d (`two_sided`, a point on the surface), or z <= d (1 + rel_tol) (one-sided: in
    front of the surface counts too). Returns (point ids [n], flat pixel ids v * W + u [n]).
    """
    H, W = depth_map.shape[-2:]
    points_w = np.asarray(points_w, np.float64)
    w2c = np.linalg.inv(np.asarray(c2w, np.float64))
    cam = points_w @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    front = z > 1e-6
    uv = np.full((len(points_w), 2), -1.0)
    uv[front] = (cam[front, :2] / z[front, None]) @ np.asarray(K)[:2, :2].T + np.asarray(K)[:2, 2]
    px = pixel_of(uv)
    inb = front & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    ids = np.nonzero(inb)[0]
    u, v = px[ids, 0], px[ids, 1]
    d = np.asarray(depth_map)[v, u]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
        if valid is not None:
            ok &= np.asarray(valid, bool)[v, u]
        ok &= (np.abs(z[ids] - d) <= rel_tol * np.abs(d)) if two_sided else (z[ids] <= d * (1.0 + rel_tol))
    return ids[ok], (v * W + u)[ok]


def visible(points_w: Any, K: Any, c2w: Any, depth_map: Any, rel_tol: float = 0.05) -> Any:
    """Which points a camera sees: in front of it, inside the image, and not occluded (bool [P]).

    `observed` with the one-sided rule: a point occluded when its z exceeds the depth at its pixel
    by more than `rel_tol * depth`; a point in front of the surface counts as visible; a pixel with
    unknown depth cannot vouch for a point. numpy or torch in, the same kind out.
    """
    torch_in = _is_torch(points_w)
    arr = lambda x: x.detach().cpu().numpy() if _is_torch(x) else np.asarray(x)  # noqa: E731
    ids, _ = observed(arr(points_w), arr(K), arr(c2w), arr(depth_map), None, rel_tol, two_sided=False)
    mask = np.zeros(len(arr(points_w)), bool)
    mask[ids] = True
    if torch_in:
        import torch

        return torch.as_tensor(mask, device=points_w.device)
    return mask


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
