import dataclasses
import functools
import math

import numpy as np
import pytest
import torch

import raster

from gaussians.model import GaussianModel
from gaussians.train import NonFiniteError, TrainConfig, evaluate, fit, render_view

# A few dozen coloured Gaussians seen by three small cameras: ground truth for fitting.
WIDTH, HEIGHT = 32, 24

# the pure-PyTorch tile rasteriser: same rules as the C++ path, no build needed
render = functools.partial(raster.render, backend="torch")


def look_at(campos: np.ndarray, target: np.ndarray = np.zeros(3)) -> np.ndarray:
    """OpenCV camera-to-world [4, 4] at campos looking at target, y down."""
    z = target - campos
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, np.cross(z, x), z, campos
    return c2w


def cameras(n_views: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """-> c2w [V, 4, 4], K [V, 3, 3] around the origin at distance 2.5."""
    angles = np.linspace(-0.4, 0.4, n_views)
    c2w = np.stack([look_at(np.array([2.5 * math.sin(a), 0.3, -2.5 * math.cos(a)])) for a in angles])
    K = np.array([[30.0, 0.0, (WIDTH - 1) / 2], [0.0, 30.0, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])
    return c2w, np.repeat(K[None], n_views, axis=0)


def ground_truth(n: int = 40, seed: int = 0) -> tuple[np.ndarray, np.ndarray, GaussianModel]:
    """-> points [n, 3], colours [n, 3] 0..1, and the opaque ground-truth model built on them."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.6, 0.6, (n, 3)).astype(np.float32)
    colors = rng.uniform(0.0, 1.0, (n, 3)).astype(np.float32)
    return points, colors, GaussianModel.from_points(points, colors, 0, init_opacity=0.8)


@torch.no_grad()
def render_views(model: GaussianModel, c2w: np.ndarray, K: np.ndarray, background=None) -> torch.Tensor:
    """-> images [V, H, W, 3]."""
    vms = torch.tensor(np.linalg.inv(c2w), dtype=torch.float32)
    Ks = torch.tensor(K, dtype=torch.float32)
    return torch.stack([render_view(model, vms[i], Ks[i], WIDTH, HEIGHT, background, render).image
                        for i in range(len(c2w))])


# a short run needs faster colour and position rates than 3DGS's 30k-step ones
FAST = TrainConfig(iterations=60, sh_degree=0, lr_sh_dc=0.03, lr_means_init=1.6e-3, lr_means_final=1.6e-4,
                   densify_from_frac=0.2, densify_until_frac=0.7, densify_interval_frac=0.1,
                   opacity_reset_frac=0.0, max_gaussians=400)


@pytest.fixture(scope="module")
def scene():
    points, colors, gt = ground_truth()
    c2w, K = cameras(3)
    images = render_views(gt, c2w, K)
    vms = torch.tensor(np.linalg.inv(c2w), dtype=torch.float32)
    return points, images, vms, torch.tensor(K, dtype=torch.float32)


def start_model(points: np.ndarray, degree: int = 0) -> GaussianModel:
    jitter = np.random.default_rng(5).normal(0, 0.05, points.shape).astype(np.float32)
    return GaussianModel.from_points(points + jitter, np.full(points.shape, 128, np.uint8), degree)


def test_loss_drops_and_density_control_grows_the_model(scene):
    points, images, vms, Ks = scene
    model = start_model(points)
    _, psnr_before, _ = evaluate(model, images, vms, Ks, render=render)
    res = fit(model, images, vms, Ks, FAST, render=render)
    assert len(res.loss) == FAST.iterations
    first, last = np.mean(res.loss[:3]), np.mean(res.loss[-6:])
    assert last < 0.5 * first, (first, last)
    _, psnr_after, ssim_after = evaluate(model, images, vms, Ks, render=render)
    assert psnr_after > psnr_before + 5.0, (psnr_before, psnr_after)
    assert 0.0 < ssim_after <= 1.0
    # densification runs at steps 18, 24, 30, 36, 42 (of 60) and nowhere else
    counts = res.num_gaussians
    changes = [i for i in range(1, len(counts)) if counts[i] != counts[i - 1]]
    assert counts[0] == 40 and counts[-1] > 40
    assert set(changes) <= {17, 23, 29, 35, 41}


def test_without_density_control_the_count_is_fixed(scene):
    points, images, vms, Ks = scene
    model = start_model(points)
    res = fit(model, images, vms, Ks, dataclasses.replace(FAST, iterations=15, densify_until_frac=0.0),
              render=render)
    assert set(res.num_gaussians) == {40}


def test_sh_degree_rises_on_schedule(scene):
    points, images, vms, Ks = scene
    model = start_model(points, degree=3)
    seen = []

    def spy(*args, **kwargs):
        seen.append(model.active_sh_degree)
        return render(*args, **kwargs)

    fit(model, images, vms, Ks, dataclasses.replace(FAST, iterations=20, sh_degree=2, sh_increase_frac=0.25),
        render=spy)
    assert seen == [0] * 5 + [1] * 5 + [2] * 10


def test_same_seed_same_run(scene):
    points, images, vms, Ks = scene
    cfg = dataclasses.replace(FAST, iterations=24, densify_from_frac=0.25, densify_interval_frac=0.25)
    runs = []
    for _ in range(2):
        m = start_model(points)
        runs.append((fit(m, images, vms, Ks, cfg, render=render).loss, m.to_arrays()))
    assert runs[0][0] == runs[1][0]
    for k in runs[0][1]:
        np.testing.assert_array_equal(runs[0][1][k], runs[1][1][k])


def test_nan_loss_names_the_iteration(scene):
    points, images, vms, Ks = scene
    calls = []

    def breaks_at_5(*args, **kwargs):
        res = render(*args, **kwargs)
        calls.append(1)
        if len(calls) == 6:
            res.image = res.image * float("nan")
        return res

    with pytest.raises(NonFiniteError, match="loss at iteration 5") as err:
        fit(start_model(points), images, vms, Ks, dataclasses.replace(FAST, iterations=10), render=breaks_at_5)
    assert err.value.iteration == 5


def test_nonfinite_parameter_is_caught_after_the_step(scene):
    points, images, vms, Ks = scene
    with pytest.raises(NonFiniteError, match="parameter 'opacity_logits' at iteration 0"):
        fit(start_model(points), images, vms, Ks, dataclasses.replace(FAST, iterations=5, lr_opacity=float("inf")),
            render=render)


def test_coarse_views_match_the_area_average_of_a_full_render(scene):
    """The scaled intrinsics put a coarse pixel where its fine block's centre is: a render at half
    size is near the 2x2 average of the full render, and nearer than with a half-pixel error in c."""
    from gaussians.train import coarse_views

    points, images, vms, Ks = scene
    _, _, gt = ground_truth()
    small, Ks_small = coarse_views(images, Ks, 2)
    assert small.shape == (3, HEIGHT // 2, WIDTH // 2, 3)
    assert torch.allclose(small[0, 0, 0], images[0, :2, :2].mean(dim=(0, 1)))
    shifted = Ks_small.clone()
    shifted[:, 0, 2] += 0.5
    with torch.no_grad():
        errs = []
        for K_use in (Ks_small, shifted):
            r = torch.stack([render_view(gt, vms[i], K_use[i], WIDTH // 2, HEIGHT // 2, None, render).image
                             for i in range(len(vms))])
            errs.append(float((r - small).abs().mean()))
    assert errs[0] < 0.02
    assert errs[0] < 0.7 * errs[1]


def test_coarse_to_fine_fits_and_ends_at_full_size(scene):
    points, images, vms, Ks = scene
    sizes = []

    def spy(*args, **kw):
        sizes.append((args[7], args[8]))
        return render(*args, **kw)

    cfg = dataclasses.replace(FAST, coarse_frac=0.5, coarse_factor=2)
    model = start_model(points)
    _, psnr_before, _ = evaluate(model, images, vms, Ks, render=render)
    result = fit(model, images, vms, Ks, cfg, render=spy)
    _, psnr_after, _ = evaluate(model, images, vms, Ks, render=render)
    assert sizes[:30] == [(WIDTH // 2, HEIGHT // 2)] * 30 and sizes[30:] == [(WIDTH, HEIGHT)] * 30
    assert psnr_after > psnr_before + 3.0
    assert np.all(np.isfinite(result.loss))
