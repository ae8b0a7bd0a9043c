"""Small test scenes for the rasteriser, built in the tests (no files)."""

from __future__ import annotations

import math

import torch


def camera(width: int, height: int, dtype=torch.float64, fov_deg: float = 60.0):
    """(viewmat [4, 4], K [3, 3]) of a camera at the origin looking down +z."""
    fx = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[fx, 0.0, (width - 1) / 2], [0.0, fx * 1.05, (height - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return torch.eye(4, dtype=dtype), K


def mixed_scene(n: int, channels: int, width: int, height: int, seed: int = 0, dtype=torch.float64) -> dict:
    """Gaussians in front of the camera, plus some behind it, some off-screen, some tiny and some
    larger than the image, with a rotated, translated camera."""
    g = torch.Generator().manual_seed(seed)
    z = 2.0 + 4.0 * torch.rand(n, generator=g, dtype=dtype)
    x = (2 * torch.rand(n, generator=g, dtype=dtype) - 1) * 0.7 * z
    y = (2 * torch.rand(n, generator=g, dtype=dtype) - 1) * 0.5 * z
    means_cam = torch.stack([x, y, z], dim=-1)
    scales = 0.03 + 0.25 * torch.rand(n, 3, generator=g, dtype=dtype)
    k = max(1, n // 10)
    means_cam[:k, 2] = -1.0 - torch.rand(k, generator=g, dtype=dtype)  # behind the camera
    means_cam[k : 2 * k, 0] = means_cam[k : 2 * k, 2] * 1.5  # beyond the right edge
    scales[2 * k : 3 * k] = 1e-3  # far below a pixel: the 0.3 px low-pass dominates
    scales[3 * k : 3 * k + max(1, k // 2)] *= 12.0  # covering the whole image
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    opacities = 0.05 + 0.9 * torch.rand(n, generator=g, dtype=dtype)
    colors = torch.rand(n, channels, generator=g, dtype=dtype)
    # a camera rotated about y and shifted, so the world frame is not the camera frame
    ang = 0.2
    R = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]], dtype=dtype)
    t = torch.tensor([0.1, -0.2, 0.3], dtype=dtype)
    viewmat = torch.eye(4, dtype=dtype)
    viewmat[:3, :3] = R
    viewmat[:3, 3] = t
    means = (means_cam - t) @ R  # world = R^T (cam - t)
    _, K = camera(width, height, dtype)
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                viewmat=viewmat, K=K, width=width, height=height)


PARAMS = ("means", "quats", "scales", "opacities", "colors")


def with_grad(scene: dict) -> dict:
    return {k: (v.detach().clone().requires_grad_(True) if k in PARAMS else v) for k, v in scene.items()}
