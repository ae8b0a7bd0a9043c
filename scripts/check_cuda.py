"""On a CUDA machine with gsplat: render one small scene with gsplat and with the CPU tile
rasteriser and print the largest differences of the outputs and gradients.

    .venv/bin/python scripts/check_cuda.py
"""

from __future__ import annotations

import pathlib
import sys
import time

import torch

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "raster"))

from raster import render  # noqa: E402
from raster_scenes import PARAMS, mixed_scene, with_grad  # noqa: E402


def main() -> int:
    if not torch.cuda.is_available():
        print("check_cuda: no CUDA device")
        return 1
    try:
        import gsplat
    except Exception as err:
        print(f"check_cuda: gsplat does not import ({err})")
        return 1
    print(f"torch {torch.__version__}, gsplat {gsplat.__version__}, {torch.cuda.get_device_name()}")
    scene = {k: (v.float() if torch.is_tensor(v) else v) for k, v in mixed_scene(2000, 9, 160, 120, seed=3).items()}
    bg = torch.linspace(0.1, 0.9, 9)
    results = {}
    for backend, device in (("cpu", "cpu"), ("gsplat", "cuda")):
        leaves = with_grad({k: (v.to(device) if torch.is_tensor(v) else v) for k, v in scene.items()})
        start = time.perf_counter()
        res = render(**leaves, background=bg.to(device), backend=backend)
        (res.image.square().sum() + res.depth.sum() + res.alpha.sum()).backward()
        if device == "cuda":
            torch.cuda.synchronize()
        ms = 1000 * (time.perf_counter() - start)
        grads = {k: leaves[k].grad.detach().cpu() for k in PARAMS}
        grads["means2d"] = res.means2d.grad.detach().cpu()
        results[backend] = (res, grads, ms)
    cpu, cpu_grads, cpu_ms = results["cpu"]
    gpu, gpu_grads, gpu_ms = results["gsplat"]
    print(f"fwd+bwd (first call) cpu {cpu_ms:.1f} ms, gsplat {gpu_ms:.1f} ms")
    for name in ("image", "alpha", "depth", "means2d"):
        a, b = getattr(cpu, name).detach(), getattr(gpu, name).detach().cpu()
        print(f"{name:10s} max |diff| {float((a - b).abs().max()):.3e}  (max |cpu| {float(a.abs().max()):.3e})")
    print(f"radii      differ on {int((cpu.radii != gpu.radii.cpu()).sum())} of {cpu.radii.numel()}")
    for k in (*PARAMS, "means2d"):
        a, b = cpu_grads[k], gpu_grads[k]
        rel = float((a - b).abs().max() / a.abs().max().clamp(min=1e-30))
        print(f"grad {k:9s} max |diff| / max |cpu| = {rel:.3e}")
    # the CUDA rows of `make bench` (bench/raster.py, bench/profile.py)
    from bench import profile as bench_profile
    from bench import raster as bench_raster

    for name, value, unit in bench_raster.measure_cuda() + bench_profile.measure_cuda():
        print(f"bench {name:28s} {value:10.3f} {unit}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
