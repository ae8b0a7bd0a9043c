"""FrozenRenderer (fixed geometry: projection, depth order and tile binning kept per camera)
against render_channels, on first use and when the kept binning is reused."""

import math

import pytest
import torch

from raster import _ext
from semantic.rendering import Camera, FrozenRenderer, Geometry, render_channels

pytestmark = pytest.mark.skipif(_ext.module() is None, reason="C++ extension unavailable")


def test_frozen_renderer_matches_render_channels_and_reuses_its_binning():
    g = torch.Generator().manual_seed(0)
    n, W, H = 600, 48, 40
    means = torch.stack([(2 * torch.rand(n, generator=g) - 1) * 1.5, (2 * torch.rand(n, generator=g) - 1) * 1.2,
                         3 + 2 * torch.rand(n, generator=g)], -1)
    geom = Geometry.from_raw(means, math.log(0.06) + 0.3 * torch.randn(n, 3, generator=g),
                             torch.randn(n, 4, generator=g), torch.randn(n, generator=g))
    fx = 0.5 * W / math.tan(math.radians(30))
    K = torch.tensor([[fx, 0.0, (W - 1) / 2], [0.0, fx, (H - 1) / 2], [0.0, 0.0, 1.0]])
    cam = Camera(torch.eye(4), K, W, H)
    frozen = FrozenRenderer(geom)
    for step in range(2):  # the second call composites over the kept binning
        values = torch.randn(n, 5, generator=g)
        grads = []
        for fn in (lambda v: frozen(v, cam), lambda v: render_channels(geom, v, cam)):
            v = values.clone().requires_grad_(True)
            out = fn(v)
            (out * torch.linspace(-1, 1, 5)).sum().backward()
            grads.append((out.detach(), v.grad))
        torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(grads[0][1], grads[1][1], rtol=1e-5, atol=1e-6)
        assert grads[0][0].abs().sum() > 0
    assert len(frozen._cache) == 1
