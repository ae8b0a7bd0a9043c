"""Roofline of the C++ tile rasteriser: its work per (pixel, Gaussian) pair against this machine's
measured peak.

Work is counted from raster/csrc/rasterize.cpp: the kernels process one tile row against one
Gaussian at a time and count (`torch.ops.econsg_raster.stats`) the rows inside the Gaussian's
1/255 box, each 16 pixel lanes: the nominal work, the same whatever the kernel does with a row.
Since session 25 a Gaussian's list holds only the tiles where its ellipse of that bound reaches, so
the rows of the tiles left out, which the kernels visited and counted before, are no longer counted:
the same scene has less nominal work than in earlier sessions' figures (README).
`raster_roofline_fraction` divides that work by the time, as in sessions 3 and 4. Since session 5
a row of a Gaussian narrower than 8 columns in the tile runs on an 8-lane window, and a row whose
powers all fall below the Gaussian's 1/255 bound skips its exp; the kernels also count the lanes
they evaluate, and `raster_roofline_fraction_evaluated` is the fraction on those (evaluated
lanes at the full per-lane flop count; skipped rows still counted). Per lane,
floating-point operations of one row step, read off the source (an FMA counts 2, a compare 1;
selects, shuffles and integer ops are not counted), with D the channels incl. depth:

  forward   36 + 2 D   power 4, exp 24 (Cody-Waite + degree-5 polynomial), alpha and
                       transmittance 6, tests 3, weight 1, accumulation 2 per channel
  backward  63 + 9 D   power and exp 28, alpha 2, tests 2, 1/(1-alpha) 2, T and weight 2, dL/dalpha
                       2, per channel 9 (feature grad, dL/dalpha term, the colour behind), conic,
                       mean and opacity grads 21

Bytes are a DRAM model that assumes no reuse between tiles: per (tile, Gaussian) list entry its id,
box, mean, conic, opacity and D features (44 + 4 D bytes), plus per pixel the outputs (forward) or
the incoming grads (backward), plus the backward's per-entry gradient slots (written and read).

The peak is measured here by a probe in the same extension: 10 independent FMA chains on the
vectors the kernels' float rows run on (`fma_probe`: 16 floats with AVX-512, 8 with AVX2), three
times before the kernels are timed and three times after, the peak the largest of the six
(`cpu_fma_probe_min_over_max` is the smallest over the largest: near 1 on a steady host), and a
streaming read of a 128 MB buffer (`read_probe`). Kernel and FMA probe are timed in CPU seconds (the threads' own run time), so the
fraction does not depend on how busy the shared machine is; `raster_fwd_bwd_cpu_ms` is that CPU
time per fwd + bwd call, summed over the threads.

  raster_roofline_fraction = achieved flop/s / min(peak flop/s, intensity x bandwidth)
  (flop/s per CPU second times the thread count, against the peak of as many cores)
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

import torch

THREADS = 2
FWD_OPS = lambda d: 36 + 2 * d  # noqa: E731
BWD_OPS = lambda d: 63 + 9 * d  # noqa: E731


def _inputs(n: int = 20000, width: int = 160, height: int = 120):
    """The projected bench scene (bench/raster.py) as the extension takes it."""
    from bench.raster import make_scene
    from raster.project import project

    sc = make_scene(n, width, height)
    with torch.no_grad():
        proj = project(sc["means"], sc["quats"], sc["scales"], sc["viewmat"], sc["K"], width, height)
        feats = torch.cat([sc["colors"], proj.depths[:, None]], 1).contiguous()
        visible = torch.nonzero(proj.radii > 0).squeeze(1)
        order = visible[torch.argsort(proj.depths[visible], stable=True)].contiguous()
    return (proj.means2d.contiguous(), proj.conics.contiguous(), sc["opacities"].contiguous(), feats,
            proj.tile_rect.to(torch.int32).contiguous(), order, width, height)


def _time(fn, reps: int, warmup: int = 3) -> tuple[float, float]:
    """Median (wall ms, process CPU ms) of fn over reps calls after `warmup` untimed ones (the
    same warm-up as bench/raster.py's rows: a fresh process's first calls run slower)."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(reps):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu.append(1000 * (time.process_time() - c0))
        wall.append(1000 * (time.perf_counter() - w0))
    return statistics.median(wall), statistics.median(cpu)


def measure(reps: int = 15) -> list[tuple[str, float, str]]:
    from raster import _ext

    ext = _ext.module()
    if ext is None:
        raise RuntimeError("the C++ rasteriser extension is unavailable")
    torch.set_num_threads(THREADS)
    # GFLOP per CPU second: three probes before the kernels and three after (below), the peak their
    # largest. On a shared host a burst of other work lowers a probe, and a peak read low would
    # flatter the fraction; the spread is reported so that a reader can judge the run.
    probes = [ext.fma_probe(20_000_000, THREADS) for _ in range(3)]
    bandwidth = max(ext.read_probe(32 * 2**20, 4, THREADS) for _ in range(3))  # GB/s, wall

    means2d, conics, opac, feats, rect, order, W, H = _inputs()
    D, N, P = feats.shape[1], means2d.shape[0], W * H
    out = ext.forward(means2d, conics, opac, feats, rect, order, W, H)
    img, t_final, n_contrib, offsets, ids, boxes = out
    g_out, g_t = torch.rand_like(img), torch.rand_like(t_final)
    entries = int(ids.numel())

    ext.stats()
    fwd_wall, fwd_cpu = _time(lambda: ext.forward(means2d, conics, opac, feats, rect, order, W, H), reps)
    rows_f, _, calls_f, _, lanes_f, _ = ext.stats().tolist()
    bwd_wall, bwd_cpu = _time(lambda: ext.backward(means2d, conics, opac, feats, offsets, ids, boxes, t_final,
                                                   n_contrib, g_out, g_t, W, H), reps)
    _, rows_b, _, calls_b, _, lanes_b = ext.stats().tolist()
    probes += [ext.fma_probe(20_000_000, THREADS) for _ in range(3)]
    peak = max(probes)
    rows_f, rows_b, lanes_f, lanes_b = rows_f / calls_f, rows_b / calls_b, lanes_f / calls_f, lanes_b / calls_b
    flops_f, flops_b = 16 * rows_f * FWD_OPS(D), 16 * rows_b * BWD_OPS(D)
    eval_flops = lanes_f * FWD_OPS(D) + lanes_b * BWD_OPS(D)
    S = 6 + D
    bytes_f = entries * (44 + 4 * D) + P * (4 * D + 8)
    bytes_b = entries * (44 + 4 * D + 2 * 4 * S + 8) + P * (4 * D + 12) + N * 4 * S
    flops, nbytes, cpu_s = flops_f + flops_b, bytes_f + bytes_b, (fwd_cpu + bwd_cpu) / 1000
    # THREADS threads at the per-core rate they reached, against THREADS cores' peak or the memory
    # roof at that intensity, whichever is lower
    achieved = THREADS * flops / cpu_s / 1e9
    bound = min(THREADS * peak, flops / nbytes * bandwidth)
    return [
        ("cpu_fma_peak_gflops_per_core", peak, "GF/s"),
        ("cpu_fma_probe_min_over_max", min(probes) / peak, ""),
        ("cpu_read_bandwidth_gbps", bandwidth, "GB/s"),
        ("raster_pair_flops_fwd", FWD_OPS(D), "flop"),
        ("raster_pair_flops_bwd", BWD_OPS(D), "flop"),
        ("raster_lane_pairs_fwd_m", 16 * rows_f / 1e6, "M"),
        ("raster_lane_pairs_bwd_m", 16 * rows_b / 1e6, "M"),
        ("raster_lanes_evaluated_fwd_m", lanes_f / 1e6, "M"),
        ("raster_lanes_evaluated_bwd_m", lanes_b / 1e6, "M"),
        ("raster_intensity_flop_per_byte", flops / nbytes, "F/B"),
        ("raster_fwd_ms_direct", fwd_wall, "ms"),
        ("raster_bwd_ms_direct", bwd_wall, "ms"),
        ("raster_fwd_bwd_cpu_ms", fwd_cpu + bwd_cpu, "ms"),
        ("raster_fwd_gflops_per_core", flops_f / (fwd_cpu / 1000) / 1e9, "GF/s"),
        ("raster_bwd_gflops_per_core", flops_b / (bwd_cpu / 1000) / 1e9, "GF/s"),
        ("raster_roofline_fraction", achieved / bound, ""),
        ("raster_roofline_fraction_evaluated",
         THREADS * eval_flops / cpu_s / 1e9 / min(THREADS * peak, eval_flops / nbytes * bandwidth), ""),
    ]


def run() -> list[tuple[str, float, str]]:
    """In a fresh interpreter with OMP_WAIT_POLICY=PASSIVE (see bench/raster.py)."""
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-m", "bench.roofline", "--json"], cwd=root, env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"bench.roofline --json failed: {proc.stderr.strip()[-2000:]}")
    return [tuple(row) for row in json.loads(proc.stdout.strip().splitlines()[-1])]


if __name__ == "__main__":
    if "--json" in sys.argv:
        print(json.dumps(measure()))
    else:
        for name, value, unit in run():
            print(f"{name:40s} {value:12.4g} {unit}")
