"""Where the time of one training step goes: a `splat_rgb` iteration (gaussians/train.py `fit`)
and a `splat_semantic` step (semantic/field.py `fit_field`, d = 6), on the 20k-Gaussian 160x120
bench scene (bench/raster.py), through the real training loops.

torch.profiler records every op; they are grouped by name:

  projection     econsg_project::*  (EWA projection, forward and backward)
  sh colour      econsg_sh::*       (view-dependent colour, forward and backward)
  sort           the visibility filter and depth order before the rasteriser (econsg_raster::depth_order)
  raster fwd     econsg_raster::forward / composite_forward / bin  (tile binning and compositing);
                 for the field (fixed geometry) also forward_record (a view's first step, which
                 records its blending weights) and replay_forward (later steps, from the record)
  raster bwd     econsg_raster::backward / composite_backward (backward_record among them) / replay_backward
  loss           econsg_losses::* for RGB; the field's cosine-CE and L2 for semantics
  optimizer      the Adam step (gaussians/adam.py's `adam_step` region, or torch's `Optimizer.step`)
  densification  densify_and_prune (its `densify` region), amortised over the iterations
  other torch    every other op (activations, concatenations, autograd glue)
  python         the rest of the step's wall time: the interpreter between ops

`project_fwd_bwd_cpu_ms` and `sh3_fwd_bwd_cpu_ms` are the raw projection and SH-colour kernels
(forward + backward, one thread, CPU time) on the same 20k Gaussians, the SH at degree 3 with C = 3:
the RGB window below runs at degree 1 (the schedule raises it every 50 iterations from 0 at each
`fit` call), while the demo spends 90 % of its iterations at degree 3.

The RGB window is iterations 300-339 of the demo's 1500-iteration schedule (densification every 10
iterations); the semantic window 40 steps after 5 warm-up steps. Ratios are within this run:
`splat_rgb_overhead_ratio` = RGB step / (raster fwd + bwd inside it), `splat_semantic_step_ratio`
= semantic step / RGB step.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import torch

THREADS = 2
N, W, H = 20000, 160, 120
RGB_WINDOW = range(300, 340)
SCHEDULE = 1500
CATEGORIES = ("projection", "sh colour", "sort", "raster fwd", "raster bwd", "loss", "optimizer",
              "densification", "other torch", "python")


def _scene(device: str = "cpu"):
    from bench.raster import make_scene
    from gaussians.model import GaussianModel
    from gaussians.sh import num_sh_coeffs, rgb_to_sh

    sc = make_scene(N, W, H, channels=3)
    g = torch.Generator().manual_seed(1)
    logit = torch.log(sc["opacities"] / (1 - sc["opacities"]))
    model = GaussianModel(sc["means"], torch.log(sc["scales"]), sc["quats"], logit,
                          rgb_to_sh(sc["colors"])[:, None], 0.05 * torch.randn(N, num_sh_coeffs(3) - 1, 3, generator=g), 3)
    views = []
    for i in range(4):  # small camera moves around the origin
        vm = torch.eye(4)
        vm[0, 3], vm[1, 3] = 0.05 * math.cos(i), 0.05 * math.sin(i)
        views.append(vm)
    return model.to(device), sc["K"].to(device), torch.stack(views).to(device)


def _category(name: str) -> str | None:
    if name.startswith("Optimizer.step") or name == "adam_step":
        return "optimizer"
    if name == "densify":
        return "densification"
    if name.startswith("econsg_project::"):
        return "projection"
    if name.startswith("econsg_sh::"):
        return "sh colour"
    if name.startswith(("econsg_raster::forward", "econsg_raster::composite_forward", "econsg_raster::bin",
                        "econsg_raster::replay_forward")):  # forward_record starts with forward
        return "raster fwd"
    if name.startswith(("econsg_raster::backward", "econsg_raster::composite_backward", "econsg_raster::replay_backward")):
        return "raster bwd"
    if name.startswith("econsg_losses::") or name == "field_loss":
        return "loss"
    if name in ("aten::argsort", "aten::sort", "aten::nonzero", "econsg_raster::depth_order"):
        return "sort"
    return None


def _categorise(prof, wall_ms: float, steps: int) -> dict[str, float]:
    """ms per step of each category. An event counts for the first categorised event on its path
    from the top (so an op inside the Adam step is optimizer time); 'other torch' is what the
    top-level events leave; 'python' is what all events leave of the wall time."""
    out = dict.fromkeys(CATEGORIES, 0.0)
    top = 0.0
    for ev in prof.events():
        ms = ev.cpu_time_total / 1000.0
        if ev.cpu_parent is None:
            top += ms
        cat = _category(ev.name)
        if cat is None:
            continue
        parent, inside = ev.cpu_parent, False
        while parent is not None:
            if _category(parent.name) is not None:
                inside = True
                break
            parent = parent.cpu_parent
        if not inside:
            out[cat] += ms
    out["other torch"] = max(0.0, top - sum(out.values()))
    out = {k: v / steps for k, v in out.items()}
    out["python"] = max(0.0, wall_ms - top / steps)
    return out


def profile_rgb(device: str = "cpu") -> tuple[dict[str, float], float]:
    from torch.profiler import ProfilerActivity, profile

    from gaussians.train import TrainConfig, fit
    from raster import render

    model, K, viewmats = _scene(device)
    with torch.no_grad():
        images = torch.stack([render(model.means, model.unit_quats(), model.scales(), model.opacities(),
                                     model.colors(torch.zeros(3, device=device)) * 0.9 + 0.05, vm, K, W, H).image
                              for vm in viewmats])
    cfg = TrainConfig(iterations=SCHEDULE, densify_min_interval=10, max_gaussians=N + 2000,
                      opacity_reset_frac=0.0)
    Ks = K[None].repeat(len(viewmats), 1, 1)
    fit(model, images, viewmats, Ks, cfg, progress=lambda r: iter(range(300, 305)))  # warm-up
    if device != "cpu":  # CUDA (gsplat): the step time only; the categories are the CPU kernels'
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        fit(model, images, viewmats, Ks, cfg, progress=lambda r: iter(RGB_WINDOW))
        torch.cuda.synchronize()
        return {}, 1000 * (time.perf_counter() - t0) / len(RGB_WINDOW)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        fit(model, images, viewmats, Ks, cfg, progress=lambda r: iter(RGB_WINDOW))
        wall = 1000 * (time.perf_counter() - t0) / len(RGB_WINDOW)
    return _categorise(prof, wall, len(RGB_WINDOW)), wall


def profile_semantic(steps: int = 40, d: int = 6, classes: int = 12) -> tuple[dict[str, float], float]:
    from torch.profiler import ProfilerActivity, profile

    from semantic.field import TrainView, fit_field
    from semantic.rendering import Camera

    model, K, viewmats = _scene()
    g = torch.Generator().manual_seed(2)
    raw = {"means": model.means.detach(), "log_scales": model.log_scales.detach(), "quats": model.quats.detach(),
           "opacity_logits": model.opacity_logits.detach(), "sh": model.sh().detach()}
    views = [TrainView(Camera(vm, K, W, H), torch.randint(-1, classes, (H, W), generator=g),
                       torch.randint(-1, 500, (H, W), generator=g)) for vm in viewmats]
    table, text = torch.randn(500, d, generator=g), torch.randn(classes, d, generator=g)
    init = torch.randn(N, d, generator=g)
    fit_field(raw, init, views, table, text, 5)  # warm-up
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        fit_field(raw, init, views, table, text, steps)
        wall = 1000 * (time.perf_counter() - t0) / steps
    return _categorise(prof, wall, steps), wall


def kernel_rows(reps: int = 20) -> list[tuple[str, float, str]]:
    """CPU ms of one forward + backward of the projection and of degree-3 SH colour, one thread."""
    model, K, viewmats = _scene()
    means, quats, scales = model.means.detach(), model.unit_quats().detach(), model.scales().detach()
    dc, rest, campos = model.sh_dc.detach(), model.sh_rest.detach(), torch.zeros(3)
    g = torch.Generator().manual_seed(3)
    g2, gc, gd, gcol = (torch.randn(*s, generator=g) for s in ((N, 2), (N, 3), (N,), (N, 3)))
    project, sh = torch.ops.econsg_project, torch.ops.econsg_sh

    def proj():
        project.forward(means, quats, scales, viewmats[0], K, W, H, 0.01)
        project.backward(means, quats, scales, viewmats[0], K, W, H, 0.01, g2, gc, gd)

    def colour():  # as gaussians/sh.py runs it: the backward reads the clamp off the colours
        sh.backward(3, means, campos, dc, rest, gcol, sh.forward(3, means, campos, dc, rest))

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = []
        for name, f in (("project_fwd_bwd_cpu_ms", proj), ("sh3_fwd_bwd_cpu_ms", colour)):
            f()
            best = math.inf
            for _ in range(3):
                t0 = time.process_time()
                for _ in range(reps):
                    f()
                best = min(best, 1000 * (time.process_time() - t0) / reps)
            rows.append((name, best, "ms"))
        return rows
    finally:
        torch.set_num_threads(threads)


def measure() -> list[tuple[str, float, str]]:
    from raster import _ext

    torch.set_num_threads(THREADS)
    rgb, rgb_ms = profile_rgb()
    sem, sem_ms = profile_semantic()
    rows = [("splat_rgb_step_ms", rgb_ms, "ms"), ("splat_semantic_step_ms", sem_ms, "ms")]
    rows += [(f"profile_rgb_{k.replace(' ', '_')}_ms", v, "ms") for k, v in rgb.items()]
    rows += [(f"profile_semantic_{k.replace(' ', '_')}_ms", v, "ms") for k, v in sem.items()]
    raster = rgb["raster fwd"] + rgb["raster bwd"]
    rows += [("splat_rgb_overhead_ratio", rgb_ms / raster if raster else float("nan"), "x"),
             ("splat_semantic_step_ratio", sem_ms / rgb_ms, "x")]
    if _ext.module() is not None:
        rows += kernel_rows()
    return rows + measure_cuda()


def measure_cuda() -> list[tuple[str, float, str]]:
    """The RGB step on CUDA (gsplat), when a device and gsplat are present (else no rows)."""
    from raster.render import _gsplat_available

    if not torch.cuda.is_available() or not _gsplat_available():
        return []
    _, ms = profile_rgb("cuda")
    return [("splat_rgb_step_ms_cuda", ms, "ms")]


def table(rows: list[tuple[str, float, str]]) -> str:
    """The breakdown as a markdown table (README)."""
    got = {n: v for n, v, _ in rows}
    lines = ["| phase | splat_rgb iteration (ms) | share | splat_semantic step (ms) | share |",
             "|---|---:|---:|---:|---:|"]
    for k in CATEGORIES:
        key = k.replace(" ", "_")
        r, s = got[f"profile_rgb_{key}_ms"], got[f"profile_semantic_{key}_ms"]
        lines.append(f"| {k} | {r:.2f} | {100 * r / got['splat_rgb_step_ms']:.0f} % | {s:.2f} | "
                     f"{100 * s / got['splat_semantic_step_ms']:.0f} % |")
    lines.append(f"| **step** | **{got['splat_rgb_step_ms']:.2f}** | | **{got['splat_semantic_step_ms']:.2f}** | |")
    return "\n".join(lines)


def run() -> list[tuple[str, float, str]]:
    """In a fresh interpreter with OMP_WAIT_POLICY=PASSIVE (see bench/raster.py); prints the table."""
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-m", "bench.profile", "--json"], cwd=root, env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"bench.profile --json failed: {proc.stderr.strip()[-2000:]}")
    rows = [tuple(row) for row in json.loads(proc.stdout.strip().splitlines()[-1])]
    print(table(rows), file=sys.stderr)
    return rows


if __name__ == "__main__":
    if "--json" in sys.argv:
        print(json.dumps(measure()))
    else:
        rows = run()
        for name, value, unit in rows:
            print(f"{name:40s} {value:10.3f} {unit}")
