"""Rasteriser benchmark: median forward + backward time of `raster.render` on the CPU path.

The scene imitates a fitted one: Gaussians spread through a box in front of the camera, sized so
the image is covered with moderate overlap. When the count changes, world scales shrink as
1/sqrt(N) so coverage stays that of the 20k scene (densified scenes split, they do not pile up).
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import time

import torch

from raster import render

CHANNELS = 9  # RGB + 6 latent channels
THREADS = 2


def make_scene(n: int, width: int, height: int, channels: int = CHANNELS, seed: int = 0) -> dict:
    """A fitted-scene-like set of n Gaussians seen by a 60-degree camera at the origin."""
    g = torch.Generator().manual_seed(seed)
    depth = 3.0 + 4.0 * torch.rand(n, generator=g)  # z in [3, 7]
    half_w = math.tan(math.radians(30.0)) * depth
    half_h = half_w * height / width
    x = (2 * torch.rand(n, generator=g) - 1) * half_w * 1.1
    y = (2 * torch.rand(n, generator=g) - 1) * half_h * 1.1
    means = torch.stack([x, y, depth], dim=-1)
    quats = torch.randn(n, 4, generator=g)
    size = 0.045 * math.sqrt(20000 / n)  # ~2.5 px sigma at 160x120, z = 5
    scales = size * torch.exp(0.5 * torch.randn(n, 3, generator=g))
    opacities = 0.05 + 0.9 * torch.rand(n, generator=g)
    colors = torch.rand(n, channels, generator=g)
    fx = 0.5 * width / math.tan(math.radians(30.0))
    K = torch.tensor([[fx, 0.0, (width - 1) / 2], [0.0, fx, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                viewmat=torch.eye(4), K=K, width=width, height=height)


WARMUP_S = 1.0  # untimed render + backward calls before the first timed row (see measure)


def _step(leaves: dict, backend: str) -> None:
    for k in ("means", "quats", "scales", "opacities", "colors"):
        leaves[k].grad = None
    res = render(**leaves, backend=backend)
    loss = res.image.abs().mean() + res.depth.mean() + res.alpha.mean()
    loss.backward()
    if leaves["means"].is_cuda:
        torch.cuda.synchronize()


def _leaves(scene: dict) -> dict:
    return {k: (v.clone().requires_grad_(True) if k in ("means", "quats", "scales", "opacities", "colors") else v)
            for k, v in scene.items()}


def time_fwd_bwd_cpu(scene: dict, reps: int = 7, backend: str = "cpu", warmup: int = 3) -> tuple[float, float]:
    """Median (wall ms, process CPU ms) of one render plus backward through image, alpha and depth,
    after `warmup` untimed calls (the first builds/loads the extension; the next ones let the
    allocator and caches settle on this scene's sizes). CPU ms is summed over all threads."""
    leaves = _leaves(scene)
    for _ in range(warmup):
        _step(leaves, backend)
    wall, cpu = [], []
    for _ in range(reps):
        c0, w0 = time.process_time(), time.perf_counter()
        _step(leaves, backend)
        wall.append(1000 * (time.perf_counter() - w0))
        cpu.append(1000 * (time.process_time() - c0))
    return statistics.median(wall), statistics.median(cpu)


def time_fwd_bwd(scene: dict, reps: int = 7, backend: str = "cpu", warmup: int = 3) -> float:
    """Median wall milliseconds of one render plus backward (`time_fwd_bwd_cpu`)."""
    return time_fwd_bwd_cpu(scene, reps, backend, warmup)[0]


def warm_up(scene: dict, seconds: float = WARMUP_S, backend: str = "cpu") -> None:
    """Untimed calls for `seconds`: a fresh process runs its first dozen calls slower than later
    ones (measured: the headline row read 24 ms when it was timed first, and the same scene 17.8 ms
    a few seconds later), so every row is timed only after this."""
    leaves = _leaves(scene)
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        _step(leaves, backend)


def run() -> list[tuple[str, float, str]]:
    """Measured in a fresh interpreter: OpenMP's wait policy is fixed when torch loads, and with
    the default (spinning) policy torch's idle OpenMP workers starve the main thread on a
    machine shared with other processes (measured 10-30x slower here). PASSIVE unless the
    caller's environment says otherwise."""
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-m", "bench.raster", "--json"], cwd=root, env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"bench.raster --json failed: {proc.stderr.strip()[-2000:]}")
    return [tuple(row) for row in json.loads(proc.stdout.strip().splitlines()[-1])]


def measure() -> list[tuple[str, float, str]]:
    old_threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        headline = make_scene(20000, 160, 120)
        warm_up(headline)
        wall, cpu = time_fwd_bwd_cpu(headline, reps=15)
        rows = [("raster_fwd_bwd_ms", wall, "ms"), ("raster_render_cpu_ms", cpu, "ms")]
        rows += _other_row_path(headline)
        for n, w, h in [(5000, 160, 120), (20000, 160, 120), (80000, 160, 120), (20000, 320, 240), (20000, 640, 480)]:
            reps = 7 if w * h * n <= 20000 * 320 * 240 else 3
            ms = time_fwd_bwd(make_scene(n, w, h), reps=reps)
            rows.append((f"raster_fwd_bwd_ms_{n // 1000}k_{w}x{h}", ms, "ms"))
    finally:
        torch.set_num_threads(old_threads)
    return rows + measure_cuda()


def _other_row_path(scene: dict) -> list[tuple[str, float, str]]:
    """The headline again on the kernels' other path for whole-row entries (the same bits): one
    16-lane vector a row where the build uses two 8-lane windows (without AVX-512), or the windows
    where it uses 16-lane rows. Which is this machine's default, and what the other would cost."""
    from raster import _ext

    ext = _ext.module()
    if ext is None:
        return []
    default = bool(ext.row_windows())
    ext.set_row_windows(not default)
    try:
        warm_up(scene)
        wall = time_fwd_bwd(scene, reps=7)
    finally:
        ext.set_row_windows(default)
    return [("raster_row_windows_default", float(default), "bool"),
            ("raster_fwd_bwd_ms_" + ("whole_rows" if default else "row_windows"), wall, "ms")]


def measure_cuda() -> list[tuple[str, float, str]]:
    """The headline row on CUDA through gsplat, when a device and gsplat are present (else none)."""
    from raster.render import _gsplat_available

    if not torch.cuda.is_available() or not _gsplat_available():
        return []
    scene = {k: (v.cuda() if torch.is_tensor(v) else v) for k, v in make_scene(20000, 160, 120).items()}
    warm_up(scene, backend="gsplat")
    return [("raster_fwd_bwd_ms_cuda", time_fwd_bwd(scene, reps=15, backend="gsplat"), "ms")]


if __name__ == "__main__":
    if "--json" in sys.argv:
        print(json.dumps(measure()))
    else:
        for name, value, unit in run():
            print(f"{name:40s} {value:10.2f} {unit}")
