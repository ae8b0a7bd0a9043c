"""The 3DGS compositing rules, on hand-built scenes whose answers are known in closed form."""

from __future__ import annotations

import pytest
import torch

from raster import render
from raster_scenes import camera

W, H = 33, 25  # odd, so the optical axis hits the centre of pixel (16, 12)
CENTRE = (12, 16)


def _layers(opacities, depths, scale=2.0, channels=None):
    """Large isotropic Gaussians on the optical axis, one per (opacity, depth)."""
    n = len(opacities)
    channels = channels or n
    viewmat, K = camera(W, H)
    means = torch.zeros(n, 3, dtype=torch.float64)
    means[:, 2] = torch.tensor(depths, dtype=torch.float64)
    colors = torch.eye(n, channels, dtype=torch.float64)  # layer i paints channel i
    return dict(means=means, quats=torch.tensor([[1.0, 0, 0, 0]] * n, dtype=torch.float64),
                scales=torch.full((n, 3), scale, dtype=torch.float64),
                opacities=torch.tensor(opacities, dtype=torch.float64), colors=colors,
                viewmat=viewmat, K=K, width=W, height=H)


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_pixel_stops_before_the_gaussian_that_would_take_T_below_1e4(backend):
    # T after each layer: 0.05, 0.0025, 1.25e-4, 6.25e-6 -> the 4th layer is never composited
    res = render(**_layers([0.95] * 5, [2.0, 3.0, 4.0, 5.0, 6.0]), backend=backend)
    px = res.image[CENTRE]
    torch.testing.assert_close(px, torch.tensor([0.95, 0.0475, 0.002375, 0.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(res.alpha[CENTRE], torch.tensor(1 - 1.25e-4, dtype=torch.float64))


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_alpha_is_clamped_to_099(backend):
    res = render(**_layers([0.9999], [3.0]), backend=backend)
    torch.testing.assert_close(res.alpha[CENTRE], torch.tensor(0.99, dtype=torch.float64))
    torch.testing.assert_close(res.depth[CENTRE], torch.tensor(3.0, dtype=torch.float64))


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_alpha_below_1_over_255_is_skipped(backend):
    faint = render(**_layers([0.0035], [3.0]), backend=backend)  # 0.0035 < 1/255 everywhere
    assert faint.alpha.abs().max() == 0 and faint.image.abs().max() == 0 and faint.depth.abs().max() == 0
    weak = render(**_layers([0.005], [3.0], scale=0.2), backend=backend)
    assert weak.alpha[CENTRE] == pytest.approx(0.005)
    drawn = weak.alpha[weak.alpha > 0]
    assert drawn.numel() > 1 and drawn.min() >= 1 / 255  # no pixel keeps a sub-threshold alpha


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_background_and_depth_compositing(backend):
    scene = _layers([0.6, 0.5], [2.0, 4.0], channels=3)
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    res = render(**scene, background=bg, backend=backend)
    t_final = 0.4 * 0.5
    torch.testing.assert_close(res.image[CENTRE], torch.tensor([0.6, 0.2, 0.0], dtype=torch.float64) + t_final * bg)
    torch.testing.assert_close(res.depth[CENTRE], torch.tensor((0.6 * 2.0 + 0.2 * 4.0) / 0.8, dtype=torch.float64))
    assert res.depth[res.alpha == 0].abs().max() == 0 if (res.alpha == 0).any() else True


def test_gaussian_behind_near_plane_is_culled():
    scene = _layers([0.8, 0.8], [0.005, 3.0])  # first one is in front of near = 0.01
    res = render(**scene, backend="cpu")
    assert res.radii.tolist()[0] == 0 and res.radii.tolist()[1] > 0
    assert res.image[..., 0].abs().max() == 0
