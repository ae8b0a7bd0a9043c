"""Photometric losses of 3DGS: L1, SSIM / D-SSIM (gaussian window 11, sigma 1.5), PSNR.

Images are [H, W, C] or [B, H, W, C] float tensors in 0..1, the layout `raster.render` returns.

`photometric_loss`, the training loss, runs as one fused C++ op (forward and backward,
raster/csrc/losses.cpp, torch.ops.econsg_losses, built with the rasteriser extension) on CPU float32 /
float64 images of one view; anything else (CUDA, a batch, a target that needs a gradient, no extension)
takes the PyTorch path below, the same maths. `ssim`, `dssim` and `l1` are always PyTorch.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


def l1(pred: Tensor, target: Tensor) -> Tensor:
    """Mean absolute error."""
    return (pred - target).abs().mean()


def _gaussian_window(size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2.0
    g = torch.exp(-(x * x) / (2.0 * sigma * sigma))
    return g / g.sum()  # [size]


@functools.lru_cache(maxsize=16)
def _blur_matrix(n: int, window: int, sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """[n, n] banded matrix applying the 1D gaussian window with zero padding along one axis."""
    g = _gaussian_window(window, sigma, dtype, device)
    idx = torch.arange(n, device=device)
    offset = idx[None, :] - idx[:, None] + window // 2  # [n, n] tap of input j for output i
    inside = (offset >= 0) & (offset < window)
    return torch.where(inside, g[offset.clamp(0, window - 1)], torch.zeros((), dtype=dtype, device=device))


def _as_bhwc(img: Tensor) -> Tensor:
    if img.ndim == 3:
        img = img[None]
    if img.ndim != 4:
        raise ValueError(f"expected an image [H, W, C] or [B, H, W, C], got shape {tuple(img.shape)}")
    return img


def ssim(pred: Tensor, target: Tensor, window: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> Tensor:
    """Mean SSIM (Wang et al. 2004) with a gaussian window, zero-padded as in the 3DGS code.

    pred, target: Tensor  # [H, W, C] or [B, H, W, C]
    """
    x, y = _as_bhwc(pred), _as_bhwc(target)
    b, h, w, c = x.shape
    # the separable blur as two banded matrix products: on a CPU this is several times faster
    # than a grouped conv2d, and exact (zero padding is in the band)
    gh = _blur_matrix(h, window, sigma, x.dtype, x.device)  # [H, H]
    gw = _blur_matrix(w, window, sigma, x.dtype, x.device)  # [W, W]
    moments = torch.cat([x, y, x * x, y * y, x * y], dim=0)  # [5B, H, W, C]
    blurred = torch.matmul(gh, moments.reshape(5 * b, h, w * c)).reshape(5 * b, h, w, c)
    blurred = torch.einsum("vw,bhwc->bhvc", gw, blurred)
    mu_x, mu_y, e_xx, e_yy, e_xy = blurred.chunk(5, dim=0)
    mu_xx, mu_yy, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    sigma_xx, sigma_yy, sigma_xy = e_xx - mu_xx, e_yy - mu_yy, e_xy - mu_xy
    num = (2.0 * mu_xy + SSIM_C1) * (2.0 * sigma_xy + SSIM_C2)
    den = (mu_xx + mu_yy + SSIM_C1) * (sigma_xx + sigma_yy + SSIM_C2)
    return (num / den).mean()


def dssim(pred: Tensor, target: Tensor) -> Tensor:
    """Structural dissimilarity as 3DGS uses it in its loss: 1 - SSIM."""
    return 1.0 - ssim(pred, target)


@functools.cache
def _fused_ops():
    """torch.ops.econsg_losses from the C++ extension, or None; imported on first use (it may build)."""
    from raster import _ext

    if _ext.module() is None or not hasattr(torch.ops.econsg_losses, "photometric_forward"):
        return None
    return torch.ops.econsg_losses


class _FusedPhotometricLoss(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pred, target, lambda_dssim):
        x = pred.detach().reshape(1, *pred.shape[-3:]).contiguous()
        y = target.detach().reshape(x.shape).contiguous()
        loss, maps = _fused_ops().photometric_forward(x, y, lambda_dssim, True)
        ctx.save_for_backward(x, y, maps)
        ctx.lambda_dssim, ctx.shape = lambda_dssim, pred.shape
        return loss

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        x, y, maps = ctx.saved_tensors
        dx = _fused_ops().photometric_backward(grad, x, y, maps, ctx.lambda_dssim)
        return dx.reshape(ctx.shape), None, None


def _fused_applies(pred: Tensor, target: Tensor, lambda_dssim) -> bool:
    return (
        isinstance(lambda_dssim, (int, float))
        and pred.device.type == "cpu"
        and target.device.type == "cpu"
        and pred.dtype in (torch.float32, torch.float64)
        and target.dtype == pred.dtype
        and pred.shape == target.shape
        and (pred.ndim == 3 or (pred.ndim == 4 and pred.shape[0] == 1))
        and pred.numel() > 0
        and not (target.requires_grad and torch.is_grad_enabled())
        and _fused_ops() is not None
    )


def photometric_loss(pred: Tensor, target: Tensor, lambda_dssim: float = 0.2) -> Tensor:
    """The 3DGS colour loss: (1 - lambda) * L1 + lambda * D-SSIM (fused C++ op where it applies)."""
    if _fused_applies(pred, target, lambda_dssim):
        lam = float(lambda_dssim)
        if pred.requires_grad and torch.is_grad_enabled():
            return _FusedPhotometricLoss.apply(pred, target, lam)
        x = pred.reshape(1, *pred.shape[-3:])
        return _fused_ops().photometric_forward(x, target.reshape(x.shape), lam, False)[0]
    return (1.0 - lambda_dssim) * l1(pred, target) + lambda_dssim * dssim(pred, target)


def psnr(pred: Tensor, target: Tensor) -> float:
    """Peak signal-to-noise ratio in dB for images in 0..1 (pred is clamped to 0..1 first)."""
    mse = float(((pred.clamp(0.0, 1.0) - target) ** 2).mean())
    return float("inf") if mse == 0.0 else -10.0 * math.log10(mse)
