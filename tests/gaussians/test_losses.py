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


# --- the fused C++ photometric loss (raster/csrc/losses.cpp) against the torch path -------------

def _torch_photometric(pred, target, lam):
    return (1.0 - lam) * l1(pred, target) + lam * dssim(pred, target)


def _fused_or_skip():
    from gaussians import losses

    if losses._fused_ops() is None:
        pytest.skip("the C++ extension did not build")
    return losses


def _pair(h, w, dtype, seed, c=3):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(h, w, c, generator=g, dtype=torch.float64)
    pred = (target + 0.1 * torch.randn(target.shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    return pred.to(dtype), target.to(dtype)


# float32: the torch path itself is off the float64 value by up to ~5e-6 relative on tiny images at
# lambda 1 (the fused op, summing in double, by ~2e-6), so the two are compared at 1e-5
TOLERANCE = {torch.float32: 1e-5, torch.float64: 1e-12}


@pytest.mark.usefixtures("one_thread")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("lam", [0.0, 0.2, 1.0])
@pytest.mark.parametrize("hw", [(7, 5), (33, 20), (120, 160), (3, 2), (1, 1)])
def test_fused_photometric_loss_matches_torch(hw, lam, dtype):
    losses = _fused_or_skip()
    pred, target = _pair(*hw, dtype, seed=hw[0] * 1000 + hw[1])
    p_fused = pred.clone().requires_grad_()
    p_torch = pred.clone().requires_grad_()
    got = losses.photometric_loss(p_fused, target, lam)
    assert got.grad_fn is not None and "Fused" in type(got.grad_fn).__name__  # the C++ op ran
    want = _torch_photometric(p_torch, target, lam)
    assert got.dtype == dtype and got.shape == ()
    tol = TOLERANCE[dtype]
    assert float(got.detach()) == pytest.approx(float(want.detach()), rel=tol, abs=tol * 1e-3)
    (g_fused,) = torch.autograd.grad(got, p_fused)
    (g_torch,) = torch.autograd.grad(want, p_torch)
    assert g_fused.shape == pred.shape
    assert float((g_fused - g_torch).abs().max()) <= tol * float(g_torch.abs().max()) + 1e-30
    # without a gradient (evaluation, no_grad) the same value
    with torch.no_grad():
        assert float(losses.photometric_loss(pred, target, lam)) == float(got.detach())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_photometric_loss_is_the_same_on_any_thread_count(dtype):
    """A training view (160x120x3) splits its rows over the threads; the per-row sums are added in
    one fixed order, so the loss and its gradient are the same bits on 1, 2 and 3 threads."""
    losses = _fused_or_skip()
    pred, target = _pair(120, 160, dtype, seed=11)
    before = torch.get_num_threads()
    got = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            p = pred.clone().requires_grad_()
            loss = losses.photometric_loss(p, target, 0.2)
            assert "Fused" in type(loss.grad_fn).__name__
            loss.backward()
            got.append((loss.detach(), p.grad))
    finally:
        torch.set_num_threads(before)
    for loss, grad in got[1:]:
        assert torch.equal(loss, got[0][0]) and torch.equal(grad, got[0][1])


@pytest.mark.usefixtures("one_thread")
def test_fused_photometric_loss_batch_of_one_channels_and_grad_scale():
    losses = _fused_or_skip()
    pred, target = _pair(10, 13, torch.float64, seed=3, c=4)
    p4 = pred[None].clone().requires_grad_()
    got = losses.photometric_loss(p4, target[None], 0.3)
    assert "Fused" in type(got.grad_fn).__name__
    want = _torch_photometric(pred, target, 0.3)
    assert float(got.detach()) == pytest.approx(float(want), rel=1e-12)
    (2.5 * got).backward()  # the incoming gradient scales the result
    p3 = pred.clone().requires_grad_()
    (2.5 * _torch_photometric(p3, target, 0.3)).backward()
    assert p4.grad.shape == (1, 10, 13, 4)
    torch.testing.assert_close(p4.grad[0], p3.grad, rtol=1e-12, atol=1e-15)


@pytest.mark.usefixtures("one_thread")
def test_fused_photometric_loss_gradcheck():
    losses = _fused_or_skip()
    pred, target = _pair(9, 8, torch.float64, seed=7)
    x = pred.clone().requires_grad_()
    assert "Fused" in type(losses.photometric_loss(x, target, 0.2).grad_fn).__name__
    assert torch.autograd.gradcheck(lambda a: losses.photometric_loss(a, target, 0.2), (x,))
    assert torch.autograd.gradcheck(lambda a: losses.photometric_loss(a, target, 1.0), (x,))


@pytest.mark.usefixtures("one_thread")
def test_photometric_loss_falls_back_to_torch_without_the_op(monkeypatch):
    from gaussians import losses
    from raster import _ext

    pred, target = _pair(12, 11, torch.float64, seed=5)
    want = _torch_photometric(pred, target, 0.2)
    monkeypatch.setattr(_ext, "module", lambda: None)
    losses._fused_ops.cache_clear()
    try:
        assert losses._fused_ops() is None
        x = pred.clone().requires_grad_()
        got = losses.photometric_loss(x, target, 0.2)
        assert "Fused" not in type(got.grad_fn).__name__
        assert float(got.detach()) == float(want)
        got.backward()
        assert x.grad is not None and x.grad.shape == pred.shape
    finally:
        losses._fused_ops.cache_clear()


@pytest.mark.usefixtures("one_thread")
def test_photometric_loss_uses_torch_where_the_op_does_not_apply():
    from gaussians import losses

    pred, target = _pair(8, 9, torch.float64, seed=11)
    # a batch of two, and a target that needs a gradient: the torch path, same value
    batch_p, batch_t = torch.stack([pred, target]), torch.stack([target, pred])
    assert float(losses.photometric_loss(batch_p, batch_t, 0.2)) == pytest.approx(
        float(_torch_photometric(batch_p, batch_t, 0.2)), rel=1e-12)
    t = target.clone().requires_grad_()
    got = losses.photometric_loss(pred, t, 0.2)
    assert "Fused" not in type(got.grad_fn).__name__
    got.backward()
    assert t.grad is not None
