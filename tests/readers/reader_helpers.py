"""Small shared helpers of the reader tests: write tiny datasets, check depth across views."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

SHARED_DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def write_rgb(path: Path, rgb: np.ndarray) -> None:  # rgb [H, W, 3] or [H, W, 4] uint8
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = rgb[..., [2, 1, 0, 3]] if rgb.shape[-1] == 4 else rgb[..., ::-1]
    assert cv2.imwrite(str(path), np.ascontiguousarray(bgr))


def write_gray(path: Path, img: np.ndarray) -> None:  # img [H, W] uint8 or uint16
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def noise_image(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def orbit_c2w(n: int, radius: float = 3.0) -> np.ndarray:
    """OpenCV cameras on a circle at z = 1, looking at the origin (world z up)."""
    out = np.zeros((n, 4, 4))
    for i in range(n):
        a = 2 * np.pi * i / max(n, 1)
        eye = np.array([radius * np.cos(a), radius * np.sin(a), 1.0])
        fwd = -eye / np.linalg.norm(eye)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        out[i] = np.eye(4)
        out[i, :3, 0], out[i, :3, 1], out[i, :3, 2], out[i, :3, 3] = right, down, fwd, eye
    return out


def project(K: np.ndarray, c2w: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [M, 2] and z-depth [M] of world points [M, 3] in an OpenCV camera."""
    w2c = np.linalg.inv(c2w)
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, pc[:, 2]


def reproject_depth(depth_a, K_a, c2w_a, depth_b, K_b, c2w_b, step: int = 1):
    """Back-project view a's depth, project into b; (fraction landing in b, relative depth
    errors [M] of those against b's depth at the nearest pixel)."""
    h, w = depth_a.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    z = depth_a[v, u]
    ok = np.isfinite(z)
    u, v, z = u[ok], v[ok], z[ok]
    pc = np.stack([(u - K_a[0, 2]) / K_a[0, 0] * z, (v - K_a[1, 2]) / K_a[1, 1] * z, z], 1)
    pw = pc @ c2w_a[:3, :3].T + c2w_a[:3, 3]
    uv, zb = project(K_b, c2w_b, pw)
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (zb > 0.05) & (ui >= 0) & (ui < depth_b.shape[1]) & (vi >= 0) & (vi < depth_b.shape[0])
    d = depth_b[vi[inside], ui[inside]]
    rel = np.abs(d - zb[inside]) / zb[inside]
    return float(inside.mean()), rel[np.isfinite(rel)]
