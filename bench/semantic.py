"""Semantic-field benchmarks: the cost of the latent field against RGB, and of querying in latent
space against decoding to D. One scene for all (bench.raster's fitted-scene imitation, 20k
Gaussians at the demo's 160x120), one rasteriser (`raster.render`, CPU path), 2 threads.

- `latent_step_ratio`: one step of the default econSG field fit (d = 6 latents rendered with the
  geometry frozen, CE + L2 loss, backward, Adam) / one RGB-only 3DGS step (SH degree 3 colours,
  L1, backward into geometry and SH, Adam). `latent_step_ratio_joint`: the paper's joint step
  (RGB + 6 latent channels in one render, L_color + CE + L2, backward into everything) / the same
  RGB-only step.
- `query_speedup`: a 640x480 rendered field, LERF relevancy of one query against the 4 canonical
  negatives in latent space (d = 6) / the same after decoding every pixel with h to D = 384 and
  comparing with T there (rendering, common to both, excluded).
- `semantic_step_ms_d{6,16,32,384}`: the frozen-geometry field step at each width (384 = no
  autoencoder, the Feature-3DGS-like baseline).
"""

from __future__ import annotations

import statistics
import time

import torch

from bench.raster import make_scene
from gaussians.sh import sh_colors
from raster import render
from semantic.autoencoder import LatentAutoencoder
from semantic.field import field_loss
from semantic.relevancy import lerf_relevancy

THREADS = 2
FEATURE_DIM = 384
NUM_CLASSES = 8


def _median_ms(step, reps: int) -> float:
    times = []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        step()
        if i > 0:  # the first call loads the extension and warms caches
            times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def _targets(scene: dict, k: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    H, W = scene["height"], scene["width"]
    labels = torch.randint(-1, NUM_CLASSES, (H, W), generator=g)
    return labels, torch.randn(H, W, k, generator=g), torch.ones(H, W, dtype=torch.bool), torch.randn(NUM_CLASSES, k, generator=g)


def rgb_step_fn(scene: dict):
    """An RGB-only 3DGS step: SH (degree 3) -> colour, render, L1, backward, Adam on everything."""
    n = scene["means"].shape[0]
    g = torch.Generator().manual_seed(1)
    p = {k: scene[k].clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities")}
    p["sh"] = (0.3 * torch.randn(n, 16, 3, generator=g)).requires_grad_(True)
    target = torch.rand(scene["height"], scene["width"], 3, generator=g)
    opt = torch.optim.Adam(list(p.values()), lr=1e-3)
    campos = torch.zeros(3)

    def step():
        colors = sh_colors(3, p["sh"], p["means"], campos)
        img = render(p["means"], p["quats"], p["scales"], p["opacities"], colors, scene["viewmat"], scene["K"],
                     scene["width"], scene["height"], backend="cpu").image
        loss = (img - target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


def latent_step_fn(scene: dict, k: int):
    """The default field step: latents only, geometry frozen."""
    n = scene["means"].shape[0]
    values = torch.randn(n, k, generator=torch.Generator().manual_seed(2)).requires_grad_(True)
    labels, target, valid, text = _targets(scene, k)
    opt = torch.optim.Adam([values], lr=0.0025)

    def step():
        F = render(scene["means"], scene["quats"], scene["scales"], scene["opacities"], values, scene["viewmat"],
                   scene["K"], scene["width"], scene["height"], backend="cpu").image
        loss, _, _ = field_loss(F, labels, target, valid, text, 0.1, 1.0, 1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


def joint_step_fn(scene: dict, k: int = 6):
    """The paper's joint step: RGB + latents in one render, L_color + CE + L2, all parameters."""
    n = scene["means"].shape[0]
    g = torch.Generator().manual_seed(1)
    p = {key: scene[key].clone().requires_grad_(True) for key in ("means", "quats", "scales", "opacities")}
    p["sh"] = (0.3 * torch.randn(n, 16, 3, generator=g)).requires_grad_(True)
    p["latents"] = torch.randn(n, k, generator=g).requires_grad_(True)
    rgb_target = torch.rand(scene["height"], scene["width"], 3, generator=g)
    labels, target, valid, text = _targets(scene, k)
    opt = torch.optim.Adam(list(p.values()), lr=1e-3)
    campos = torch.zeros(3)

    def step():
        colors = torch.cat([sh_colors(3, p["sh"], p["means"], campos), p["latents"]], 1)
        out = render(p["means"], p["quats"], p["scales"], p["opacities"], colors, scene["viewmat"], scene["K"],
                     scene["width"], scene["height"], backend="cpu").image
        loss, _, _ = field_loss(out[..., 3:], labels, target, valid, text, 0.1, 1.0, 1.0)
        loss = loss + (out[..., :3] - rgb_target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


def query_times(width: int = 640, height: int = 480, d: int = 6, reps: int = 5) -> tuple[float, float]:
    """(latent ms, decoded ms) of one query's relevancy map over a rendered width x height field."""
    g = torch.Generator().manual_seed(3)
    model = LatentAutoencoder(FEATURE_DIM, d).eval()
    field = torch.randn(height, width, d, generator=g)
    q_d, neg_d = torch.randn(1, FEATURE_DIM, generator=g), torch.randn(4, FEATURE_DIM, generator=g)
    with torch.no_grad():
        q_z, neg_z = model.encode(q_d), model.encode(neg_d)
        latent = _median_ms(lambda: lerf_relevancy(field, q_z, neg_z), reps)
        decoded = _median_ms(lambda: lerf_relevancy(model.decode(field), q_d, neg_d), max(2, reps // 2))
    return latent, decoded


def run() -> list[tuple[str, float, str]]:
    old = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        scene = make_scene(20000, 160, 120, channels=3)
        rgb_ms = _median_ms(rgb_step_fn(scene), 5)
        rows = [("semantic_rgb_step_ms", rgb_ms, "ms")]
        steps = {}
        for k, reps in ((6, 5), (16, 5), (32, 3), (FEATURE_DIM, 2)):
            steps[k] = _median_ms(latent_step_fn(scene, k), reps)
            rows.append((f"semantic_step_ms_d{k}", steps[k], "ms"))
        joint_ms = _median_ms(joint_step_fn(scene), 5)
        rows += [("semantic_joint_step_ms_d6", joint_ms, "ms"),
                 ("latent_step_ratio", steps[6] / rgb_ms, "x"),
                 ("latent_step_ratio_joint", joint_ms / rgb_ms, "x"),
                 ("full_dim_step_ratio", steps[FEATURE_DIM] / rgb_ms, "x")]
        latent_ms, decoded_ms = query_times()
        rows += [("query_latent_ms_640x480", latent_ms, "ms"), ("query_decoded_ms_640x480", decoded_ms, "ms"),
                 ("query_speedup", decoded_ms / latent_ms, "x")]
    finally:
        torch.set_num_threads(old)
    return rows


if __name__ == "__main__":
    for name, value, unit in run():
        print(f"{name:34s} {value:10.2f} {unit}")
