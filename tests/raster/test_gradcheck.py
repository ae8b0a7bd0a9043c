"""float64 gradcheck of the hand-written backward of the C++ tile rasteriser."""

from __future__ import annotations

import torch

from raster import _ext, render
from raster.project import project
from raster_scenes import camera


def _tiny_scene(n=5, channels=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.stack(
        [(torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 1.5,
         (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 1.0,
         2.0 + torch.rand(n, generator=g, dtype=torch.float64)], dim=-1)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = 0.1 + 0.2 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    opacities = 0.3 + 0.5 * torch.rand(n, generator=g, dtype=torch.float64)
    colors = torch.rand(n, channels, generator=g, dtype=torch.float64)
    return means, quats, scales, opacities, colors


def _projections(*outputs, k=3, seed=0):
    """k random linear functionals of each output: gradcheck then needs k backward passes per
    output instead of one per pixel, and still checks the full gradient in random directions."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for out in outputs:
        weights = torch.randn(k, out.numel(), generator=g, dtype=out.dtype)
        rows.append(weights @ out.reshape(-1))
    return torch.cat(rows)


def test_gradcheck_rasterize_kernel():
    W, H = 20, 18  # two tiles across, two down
    viewmat, K = camera(W, H)
    means, quats, scales, opacities, colors = _tiny_scene()
    proj = project(means, quats, scales, viewmat, K, W, H)
    features = torch.cat([colors, proj.depths[:, None]], dim=1)
    visible = torch.nonzero(proj.radii > 0).squeeze(1)
    order = visible[torch.argsort(proj.depths[visible])]
    inputs = [t.detach().clone().requires_grad_(True) for t in (proj.means2d, proj.conics, opacities, features)]

    def fn(m2d, conics, opac, feat):
        return _projections(*_ext._RasterizeTiles.apply(m2d, conics, opac, feat, proj.tile_rect, order, W, H))

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_render_end_to_end():
    W, H = 18, 17
    viewmat, K = camera(W, H)
    params = [t.requires_grad_(True) for t in _tiny_scene(n=4, channels=3, seed=1)]
    bg = torch.tensor([0.3, 0.5, 0.7], dtype=torch.float64)

    def fn(*p):
        res = render(*p, viewmat, K, W, H, background=bg, backend="cpu")
        return _projections(res.image, res.alpha, res.depth)

    assert torch.autograd.gradcheck(fn, params, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_composite_head_with_background_and_depth():
    """`_ext.composite_tiles` (render's one-node head): every input, the background included."""
    W, H = 18, 17
    viewmat, K = camera(W, H)
    means, quats, scales, opacities, colors = _tiny_scene(n=5, channels=2, seed=2)
    proj = project(means, quats, scales, viewmat, K, W, H)
    inputs = [t.detach().clone().requires_grad_(True)
              for t in (proj.means2d, proj.conics, opacities, colors, proj.depths, torch.tensor([0.3, 0.8], dtype=torch.float64))]

    def fn(m2d, conics, opac, col, depths, bg):
        return _projections(*_ext.composite_tiles(m2d, conics, opac, col, depths, proj.radii, proj.tile_rect, W, H, bg))

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)
