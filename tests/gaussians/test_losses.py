import math

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from gaussians.losses import dssim, l1, photometric_loss, psnr, ssim


def ssim_numpy(x: np.ndarray, y: np.ndarray) -> float:
    """Independent SSIM: scipy's gaussian filter with radius 5 (window 11), zero padding."""
    f = lambda a: np.stack([gaussian_filter(a[..., c], 1.5, truncate=5 / 1.5, mode="constant")  # noqa: E731
                            for c in range(a.shape[-1])], axis=-1)
    mx, my = f(x), f(y)
    sxx, syy, sxy = f(x * x) - mx * mx, f(y * y) - my * my, f(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return float((((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))).mean())


def test_ssim_matches_an_independent_implementation():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (24, 31, 3))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    got = float(ssim(torch.tensor(x), torch.tensor(y)))
    assert got == pytest.approx(ssim_numpy(x, y), abs=1e-6)
    assert 0.3 < got < 0.99


def test_ssim_of_identical_images_is_one_and_falls_with_noise():
    x = torch.rand(20, 20, 3, dtype=torch.float64)
    assert float(ssim(x, x)) == pytest.approx(1.0)
    assert float(dssim(x, x)) == pytest.approx(0.0, abs=1e-12)
    noisy = [float(ssim(x, (x + s * torch.randn_like(x)).clamp(0, 1))) for s in (0.05, 0.2)]
    assert noisy[0] > noisy[1]


def test_batched_ssim_equals_mean_of_single():
    x, y = torch.rand(2, 16, 16, 3, dtype=torch.float64), torch.rand(2, 16, 16, 3, dtype=torch.float64)
    single = (ssim(x[0], y[0]) + ssim(x[1], y[1])) / 2
    assert float(ssim(x, y)) == pytest.approx(float(single))


def test_psnr_l1_and_loss_mix():
    x = torch.zeros(10, 10, 3)
    y = torch.full((10, 10, 3), 0.1)
    assert psnr(y, x) == pytest.approx(20.0, abs=1e-4)  # mse 0.01
    assert psnr(x, x) == math.inf
    assert psnr(torch.full((4, 4, 3), 2.0), torch.ones(4, 4, 3)) == math.inf  # prediction clamped to 1
    assert float(l1(y, x)) == pytest.approx(0.1)
    lam = 0.2
    want = (1 - lam) * float(l1(y, x)) + lam * float(dssim(y, x))
    assert float(photometric_loss(y, x, lam)) == pytest.approx(want)


def test_ssim_is_differentiable():
    x = torch.rand(12, 12, 3, dtype=torch.float64, requires_grad=True)
    y = torch.rand(12, 12, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: ssim(a, y), (x,))
