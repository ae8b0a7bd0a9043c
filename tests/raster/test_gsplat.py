"""gsplat (CUDA) against the CPU tile rasteriser; skipped without CUDA and gsplat."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from raster import render
from raster_scenes import PARAMS, mixed_scene, with_grad

needs_gsplat = pytest.mark.skipif(
    not torch.cuda.is_available() or importlib.util.find_spec("gsplat") is None,
    reason="needs a CUDA device and the gsplat package",
)


@pytest.mark.cuda
@needs_gsplat
def test_gsplat_matches_cpu_path():
    scene = {k: (v.float() if torch.is_tensor(v) else v) for k, v in mixed_scene(300, 9, 64, 48, seed=3).items()}
    bg = torch.linspace(0.1, 0.9, 9)
    out = {}
    for backend, device in (("cpu", "cpu"), ("auto", "cuda")):
        leaves = with_grad({k: (v.to(device) if torch.is_tensor(v) else v) for k, v in scene.items()})
        res = render(**leaves, background=bg.to(device), backend=backend)
        (res.image.square().sum() + res.depth.sum() + res.alpha.sum()).backward()
        out[backend] = (res, {k: leaves[k].grad.cpu() for k in PARAMS})
    (cpu, cpu_grads), (gpu, gpu_grads) = out["cpu"], out["auto"]
    torch.testing.assert_close(gpu.image.cpu(), cpu.image, atol=2e-3, rtol=1e-3)
    torch.testing.assert_close(gpu.alpha.cpu(), cpu.alpha, atol=2e-3, rtol=1e-3)
    assert gpu.means2d.grad is not None and gpu.means2d.shape == cpu.means2d.shape
    torch.testing.assert_close(gpu.means2d.detach().cpu(), cpu.means2d.detach(), atol=1e-3, rtol=1e-4)
    for k in ("colors", "opacities", "means"):
        err = (gpu_grads[k] - cpu_grads[k]).abs().max() / cpu_grads[k].abs().max()
        assert err < 2e-2, (k, float(err))
