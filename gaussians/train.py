"""The 3DGS optimisation loop, shared by the Gaussian-fitting stages.

`fit` takes the training views as tensors and a GaussianModel and runs Adam on L1 + D-SSIM with
3DGS's learning rates, its exponentially decaying position rate (scaled by the scene extent), its
SH-degree schedule and adaptive density control, every schedule stretched to the iteration count.
It renders through `raster.render` unless a `render` callable of the same signature is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
import torch
from torch import Tensor

from gaussians import adam
from gaussians import densify as dc
from gaussians.losses import photometric_loss, psnr, ssim
from gaussians.model import GaussianModel


class NonFiniteError(RuntimeError):
    """A NaN or inf appeared in the loss or the parameters; `iteration` is 0-based."""

    def __init__(self, iteration: int, what: str):
        super().__init__(f"non-finite {what} at iteration {iteration}")
        self.iteration = iteration
        self.what = what


# the config lives in a torch-free module so stage modules can nest it
from gaussians.config import TrainConfig  # noqa: E402


@dataclass
class FitResult:
    loss: list[float] = field(default_factory=list)
    num_gaussians: list[int] = field(default_factory=list)


def make_optimizer(model: GaussianModel, cfg: TrainConfig, extent: float,
                   extra: dict[str, float] | None = None) -> torch.optim.Adam:
    """Adam with one named group per per-Gaussian tensor (densify edits them by name). torch's
    fused Adam: one C++ pass over every tensor (4-5x faster than the per-op path on the CPU for
    20k Gaussians: bench/profile.py's optimizer row), same update rule."""
    lrs = {"means": cfg.lr_means_init * extent, "log_scales": cfg.lr_scales, "quats": cfg.lr_quats,
           "opacity_logits": cfg.lr_opacity, "sh_dc": cfg.lr_sh_dc, "sh_rest": cfg.lr_sh_rest, **(extra or {})}
    groups = [{"params": [getattr(model, name)], "lr": lr, "name": name} for name, lr in lrs.items()]
    return torch.optim.Adam(groups, lr=0.0, eps=1e-15, fused=True)


def position_lr(it: int, cfg: TrainConfig, extent: float) -> float:
    """Log-linear decay from lr_means_init to lr_means_final over the run (3DGS's expon_lr)."""
    t = min(max(it / max(cfg.iterations, 1), 0.0), 1.0)
    return math.exp(math.log(cfg.lr_means_init * extent) * (1 - t) + math.log(cfg.lr_means_final * extent) * t)


def camera_centers(viewmats: Tensor) -> Tensor:
    """viewmats: [V, 4, 4] world->camera -> centres [V, 3] world."""
    R, t = viewmats[:, :3, :3], viewmats[:, :3, 3]
    return -(R.transpose(1, 2) @ t[..., None])[..., 0]


def coarse_views(images: Tensor, Ks: Tensor, factor: int) -> tuple[Tensor, Tensor]:
    """Training views at 1/factor of the size: images [V, H, W, C] area-averaged over factor x factor
    blocks (a remainder row or column is dropped) and intrinsics [V, 3, 3] scaled to match. Pixel
    (row v, col u) has its centre at (u, v), so a coarse pixel j covers fine pixels f j .. f j + f - 1
    and sits at fine position f j + (f - 1) / 2: c' = (c - (f - 1) / 2) / f."""
    f = int(factor)
    h, w = images.shape[1] // f, images.shape[2] // f
    crop = images[:, :h * f, :w * f].permute(0, 3, 1, 2)
    small = torch.nn.functional.avg_pool2d(crop, f).permute(0, 2, 3, 1).contiguous()
    Ks_small = Ks.clone()
    Ks_small[:, :2, :] = Ks[:, :2, :] / f
    Ks_small[:, 0, 2] = (Ks[:, 0, 2] - 0.5 * (f - 1)) / f
    Ks_small[:, 1, 2] = (Ks[:, 1, 2] - 0.5 * (f - 1)) / f
    return small, Ks_small


def _default_render():
    import raster  # noqa: PLC0415 — the rasteriser is heavy (it may build a C++ extension)

    return raster.render


def render_view(model: GaussianModel, viewmat: Tensor, K: Tensor, width: int, height: int,
                background: Tensor | None, render: Callable | None = None, colors: Tensor | None = None):
    """Render the model from one camera; `colors` [N, C] overrides the SH colour (e.g. latents)."""
    render = render or _default_render()
    campos = camera_centers(viewmat[None])[0]
    feats = model.colors(campos) if colors is None else colors
    # the raw quaternions: every renderer normalises them (raster.render), so a separate normalisation
    # here would only add autograd nodes
    return render(model.means, model.quats, model.scales(), model.opacities(), feats, viewmat, K,
                  width, height, background=background)


def fit(model: GaussianModel, images: Tensor, viewmats: Tensor, Ks: Tensor, cfg: TrainConfig,
        background: Tensor | None = None, render: Callable | None = None,
        progress: Callable[[Iterable], Iterable] | None = None) -> FitResult:
    """Optimise `model` in place on the training views.

    images: Tensor    # [V, H, W, 3] float 0..1
    viewmats: Tensor  # [V, 4, 4] world -> camera (OpenCV)
    Ks: Tensor        # [V, 3, 3]
    background: Tensor | None  # [3]; None = black
    Raises NonFiniteError naming the iteration when the loss or a parameter stops being finite.
    """
    render = render or _default_render()
    torch.manual_seed(cfg.seed)
    order_rng = np.random.default_rng(cfg.seed)
    split_gen = torch.Generator().manual_seed(cfg.seed + 1)
    bg_gen = torch.Generator().manual_seed(cfg.seed + 2)
    n_views, height, width = images.shape[0], images.shape[1], images.shape[2]
    coarse_until = int(round(cfg.coarse_frac * cfg.iterations))
    if cfg.coarse_factor > 1 and coarse_until > 0 and height >= cfg.coarse_factor and width >= cfg.coarse_factor:
        coarse_images, coarse_Ks = coarse_views(images, Ks, cfg.coarse_factor)
    else:
        coarse_until = 0
    extent = dc.camera_extent(camera_centers(viewmats))
    schedule = dc.DensifySchedule.scaled(cfg.iterations, cfg.densify_from_frac, cfg.densify_until_frac,
                                         cfg.densify_interval_frac, cfg.opacity_reset_frac, cfg.densify_min_interval)
    sh_every = max(1, int(round(cfg.sh_increase_frac * cfg.iterations)))
    model.active_sh_degree = 0
    optimizer = make_optimizer(model, cfg, extent)
    device = model.means.device
    stats = dc.GradStats(model.num_gaussians, device)
    fixed_bg = background if background is not None else torch.zeros(3, device=device)
    result = FitResult()
    queue: list[int] = []
    steps = progress(range(cfg.iterations)) if progress is not None else range(cfg.iterations)
    set_postfix = getattr(steps, "set_postfix", None)
    for it in steps:
        if not queue:
            queue = order_rng.permutation(n_views).tolist()
        v = queue.pop()
        for group in optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = position_lr(it, cfg, extent)
        if it > 0 and it % sh_every == 0 and model.active_sh_degree < min(cfg.sh_degree, model.max_sh_degree):
            model.active_sh_degree += 1
        bg = torch.rand(3, generator=bg_gen).to(device) if cfg.random_background else fixed_bg
        if it < coarse_until:  # coarse-to-fine: an early iteration at 1/coarse_factor of the size
            target, K_v = coarse_images[v], coarse_Ks[v]
        else:
            target, K_v = images[v], Ks[v]
        w_v, h_v = target.shape[1], target.shape[0]
        res = render_view(model, viewmats[v], K_v, w_v, h_v, bg, render)
        loss = photometric_loss(res.image, target, cfg.lambda_dssim)
        if not bool(torch.isfinite(loss)):
            raise NonFiniteError(it, "loss")
        loss.backward()
        step = it + 1
        means2d_grad = getattr(res.means2d, "grad", None)  # retained by raster.render
        if step <= schedule.stop and means2d_grad is not None:
            # the gradient in NDC units at either size; radii in full-size pixels
            radii = res.radii if it >= coarse_until else res.radii * cfg.coarse_factor
            stats.update(means2d_grad, radii, w_v, h_v)
        adam.step(optimizer)  # torch's fused Adam, bit for bit (gaussians/adam.py)
        optimizer.zero_grad(set_to_none=True)
        bad = model.first_nonfinite()
        if bad is not None:
            raise NonFiniteError(it, f"parameter {bad!r}")
        if schedule.densify_now(it):
            with torch.profiler.record_function("densify"):  # a named region for bench/profile.py
                dc.densify_and_prune(model, optimizer, stats, cfg.densify_grad_threshold, extent, cfg.percent_dense,
                                     cfg.min_opacity, schedule.prune_large_now(it), cfg.max_world_size,
                                     cfg.max_screen_size, cfg.max_gaussians, split_gen)
            stats = dc.GradStats(model.num_gaussians, device)
        if schedule.reset_now(it):
            dc.reset_opacity(model, optimizer)
        result.loss.append(float(loss.detach()))
        result.num_gaussians.append(model.num_gaussians)
        if set_postfix is not None and (it % 25 == 0 or step == cfg.iterations):
            set_postfix(loss=f"{result.loss[-1]:.4f}", gaussians=model.num_gaussians, refresh=False)
    return result


@torch.no_grad()
def evaluate(model: GaussianModel, images: Tensor, viewmats: Tensor, Ks: Tensor,
             background: Tensor | None = None, render: Callable | None = None) -> tuple[Tensor, float, float]:
    """Render every view at the model's active degree -> (renders [V, H, W, 3] in 0..1, mean PSNR, mean SSIM)."""
    n, height, width = images.shape[0], images.shape[1], images.shape[2]
    renders = torch.zeros_like(images)
    psnrs, ssims = [], []
    for v in range(n):
        img = render_view(model, viewmats[v], Ks[v], width, height, background, render).image.clamp(0.0, 1.0)
        renders[v] = img
        psnrs.append(psnr(img, images[v]))
        ssims.append(float(ssim(img, images[v])))
    return renders, float(np.mean(psnrs)) if n else float("nan"), float(np.mean(ssims)) if n else float("nan")
