"""The 3DGS semantic field: one vector per Gaussian, alpha-blended like colour, fitted to CRR.

L = lambda_2d * CE(cos(F, T_z) / temperature, Y) + lambda_sem * L2(F, g(F2D_crr)) [+ L_color]
with F the rendered field, T_z = g(T), Y the CRR labels (-1 ignored) and g(F2D_crr) the encoded CRR
feature of each pixel (pixels without one skipped). The same code fits the full-dimension
baseline: then the vectors live in D, T_z = T and the target is F2D_crr itself.

`consensus_labels` replaces each view's own Y by a multi-view consistent one: every Gaussian
collects the CRR labels of the train pixels it is blended into (weighted by its blending weight
there), keeps the majority, and the per-Gaussian majority is rendered back into each view.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from gaussians import adam
from semantic.autoencoder import cosine_logits, masked_cross_entropy
from semantic.rendering import Camera, FrozenRenderer, Geometry, render_channels, view_colors


def nearest_point_init(means: np.ndarray,  # [N, 3] Gaussian centres
                       points: np.ndarray,  # [P, 3] SfM points
                       point_values: np.ndarray,  # [P, k] g(M) (or M for the full baseline)
                       usable: np.ndarray | None = None,  # [P] bool: points that saw a feature
                       ) -> np.ndarray:  # [N, k]
    """Each Gaussian starts from the value of its nearest (usable) SfM point."""
    from scipy.spatial import cKDTree

    pts, vals = np.asarray(points, np.float64), np.asarray(point_values, np.float32)
    if usable is not None and usable.any():
        pts, vals = pts[usable], vals[usable]
    _, idx = cKDTree(pts).query(np.asarray(means, np.float64), k=1)
    return vals[idx].copy()


def field_loss(rendered: Tensor,  # [H, W, k] F
               labels: Tensor,  # [H, W] i64 Y, -1 ignored
               target: Tensor,  # [H, W, k] g(F2D_crr)
               target_valid: Tensor,  # [H, W] bool
               text: Tensor,  # [C, k] T_z
               temperature: float, lambda_2d: float, lambda_sem: float,
               ) -> tuple[Tensor, Tensor, Tensor]:
    """(total, ce, l2); L2 is the squared distance per pixel, averaged over pixels with a target.

    On CPU tensors where only `rendered` needs a gradient this is one C++ pass
    (torch.ops.econsg_losses.field_forward, which also computes the gradient); elsewhere, and as
    its reference, `field_loss_torch`."""
    ops = _fused_field_ops(rendered, labels, target, target_valid, text, temperature)
    if ops is None:
        return field_loss_torch(rendered, labels, target, target_valid, text, temperature, lambda_2d, lambda_sem)
    k = rendered.shape[-1]
    args = (labels.reshape(-1).contiguous(), target.detach().reshape(-1, k).contiguous(),
            target_valid.reshape(-1).contiguous(), text.detach().contiguous(), float(temperature))
    if rendered.requires_grad and torch.is_grad_enabled():
        ce, l2 = _FusedFieldLoss.apply(rendered, *args)
    else:
        losses = ops.field_forward(rendered.detach().reshape(-1, k).contiguous(), *args, False)[0]
        ce, l2 = losses[0], losses[1]
    return lambda_2d * ce + lambda_sem * l2, ce, l2


def _fused_field_ops(rendered, labels, target, target_valid, text, temperature):
    """torch.ops.econsg_losses where the fused field loss applies, else None."""
    if not (isinstance(temperature, (int, float)) and temperature > 0
            and all(isinstance(t, Tensor) and t.device.type == "cpu" for t in (rendered, labels, target, target_valid, text))
            and rendered.dtype in (torch.float32, torch.float64)
            and target.dtype == rendered.dtype and text.dtype == rendered.dtype
            and labels.dtype == torch.int64 and target_valid.dtype == torch.bool
            and rendered.dim() >= 1 and rendered.shape[-1] >= 1 and text.dim() == 2 and text.shape[1] == rendered.shape[-1]
            and target.shape == rendered.shape and labels.shape == rendered.shape[:-1]
            and target_valid.shape == labels.shape
            and not (torch.is_grad_enabled() and (target.requires_grad or text.requires_grad))):
        return None
    from gaussians.losses import _fused_ops

    ops = _fused_ops()
    return ops if ops is not None and hasattr(ops, "field_forward") else None


class _FusedFieldLoss(torch.autograd.Function):
    """(ce, l2) of `field_loss` in one node; the forward pass also writes d ce / dF and d l2 / dF."""

    @staticmethod
    def forward(ctx, rendered, labels, target, valid, text, temperature):
        k = rendered.shape[-1]
        losses, d_ce, d_l2 = torch.ops.econsg_losses.field_forward(
            rendered.detach().reshape(-1, k).contiguous(), labels, target, valid, text, temperature, True)
        ctx.save_for_backward(d_ce, d_l2)
        ctx.shape = rendered.shape
        return losses[0], losses[1]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_ce, g_l2):
        d_ce, d_l2 = ctx.saved_tensors
        grad = d_ce * g_ce + d_l2 * g_l2
        return grad.reshape(ctx.shape), None, None, None, None, None


def field_loss_torch(rendered: Tensor, labels: Tensor, target: Tensor, target_valid: Tensor, text: Tensor,
                     temperature: float, lambda_2d: float, lambda_sem: float) -> tuple[Tensor, Tensor, Tensor]:
    """`field_loss` in composed torch ops (any device; the fused op's reference)."""
    k = rendered.shape[-1]
    flat = rendered.reshape(-1, k)
    ce = masked_cross_entropy(cosine_logits(flat, text, temperature), labels.reshape(-1))
    valid = target_valid.reshape(-1)
    if bool(valid.any()):
        l2 = ((flat[valid] - target.reshape(-1, k)[valid]) ** 2).sum(-1).mean()
    else:
        l2 = flat.sum() * 0.0
    return lambda_2d * ce + lambda_sem * l2, ce, l2


def blend_votes(geom: Geometry, labelled: Iterable[tuple[Camera, Tensor]],  # (camera, [H, W] i64, -1 none)
                num_classes: int) -> Tensor:  # [N, C]
    """votes[i, c] = sum over the pixels p labelled c of Gaussian i's blending weight
    w_i(p) = alpha_i(p) T_i(p), over every (camera, label map): the gradient of
    sum_p <F(p), onehot(Y(p))> with respect to its channel values (one forward and backward pass
    of the rasteriser per view)."""
    n = geom.means.shape[0]
    votes = torch.zeros(n, num_classes)
    for camera, labels in labelled:
        values = torch.zeros(n, num_classes, requires_grad=True)
        rendered = render_channels(geom, values, camera)
        onehot = F.one_hot(labels.clamp(min=0), num_classes).to(rendered.dtype) * (labels >= 0)[..., None]
        (rendered * onehot).sum().backward()
        votes += values.grad
    return votes


def consensus_labels(geom: Geometry, views: Sequence["TrainView"], num_classes: int,
                     min_weight: float = 0.5) -> tuple[list[Tensor], Tensor]:
    """Multi-view consistent labels for the train views -> (one [H, W] i64 map per view, -1 where
    the rendered vote weighs less than `min_weight`; the per-Gaussian class [N], -1 for Gaussians
    no labelled pixel reaches).

    A Gaussian's vote for class c is sum over train pixels p labelled c of its blending weight
    w_i(p) = alpha_i(p) T_i(p): the gradient of sum_p <F(p), onehot(Y(p))> with respect to its
    channel values, so one forward and backward pass of the rasteriser per view computes it.
    """
    n = geom.means.shape[0]
    votes = blend_votes(geom, [(view.camera, view.labels) for view in views], num_classes)
    best = votes.argmax(dim=1)
    best[votes.sum(dim=1) <= 0] = -1
    onehot_g = F.one_hot(best.clamp(min=0), num_classes).float() * (best >= 0)[:, None]
    maps = []
    with torch.no_grad():
        for view in views:
            rendered = render_channels(geom, onehot_g, view.camera)
            y = rendered.argmax(dim=-1)
            y[rendered.sum(dim=-1) < min_weight] = -1
            maps.append(y.long())
    return maps, best


@dataclass
class TrainView:
    camera: Camera
    labels: Tensor  # [H, W] i64 CRR labels Y, -1 none
    feature_index: Tensor  # [H, W] i64 row of the target table, -1 none
    image: Tensor | None = None  # [H, W, 3] in [0, 1], only for L_color


@dataclass
class FitResult:
    values: Tensor  # [N, k] fitted field
    loss: list[float]
    loss_ce: list[float]
    loss_sem: list[float]
    step_ms: float  # median wall time of one step (render + loss + backward + Adam)
    geometry: dict[str, Tensor] | None = None  # raw geometry + sh when refined jointly


def fit_field(geometry_raw: dict[str, Tensor],  # means, log_scales, quats, opacity_logits, sh
              init: Tensor,  # [N, k]
              views: Sequence[TrainView],
              target_table: Tensor,  # [rows, k] g(F2D_crr) rows (or F2D_crr for the full baseline)
              text: Tensor,  # [C, k] T_z
              iterations: int, lr: float = 0.0025, temperature: float = 0.1,
              lambda_2d: float = 1.0, lambda_sem: float = 1.0, refine_geometry: bool = False,
              seed: int = 0, progress: Callable[[Iterable], Iterable] = iter,
              background_rgb: Tensor | None = None,  # [3]
              ) -> FitResult:
    """Adam on the field (and, with `refine_geometry`, on geometry and SH with L_color = L1)."""
    gen = torch.Generator().manual_seed(seed)
    values = init.detach().clone().float().requires_grad_(True)
    groups: list[dict] = [{"params": [values], "lr": lr}]
    raw = {n: t.detach().clone().float() for n, t in geometry_raw.items()}
    if refine_geometry:
        # 3DGS learning rates for geometry and colour (position scaled by the scene extent).
        extent = float((raw["means"] - raw["means"].mean(0)).norm(dim=-1).max()) or 1.0
        geo_lr = {"means": 1.6e-4 * extent, "log_scales": 5e-3, "quats": 1e-3, "opacity_logits": 5e-2, "sh": 2.5e-3}
        for n, r in geo_lr.items():
            raw[n].requires_grad_(True)
            groups.append({"params": [raw[n]], "lr": r})
    opt = torch.optim.Adam(groups, fused=True)  # one C++ pass (gaussians/train.py make_optimizer)
    frozen = None if refine_geometry else Geometry.from_raw(raw["means"], raw["log_scales"], raw["quats"], raw["opacity_logits"])
    # fixed geometry: each view's projection and binning order once, not every step
    frozen_render = FrozenRenderer(frozen) if frozen is not None else None
    targets: dict[int, Tensor] = {}  # each view's g(F2D_crr) image, gathered on first use
    pixels = sum(int(v.feature_index.numel()) for v in views)
    cache_targets = 4 * pixels * int(target_table.shape[1]) <= 512 * 2**20  # not the full-D baseline
    k = values.shape[1]
    losses, ces, sems, times = [], [], [], []
    for _ in progress(range(iterations)):
        t0 = time.perf_counter()
        view = views[int(torch.randint(len(views), (1,), generator=gen))]
        geom = frozen or Geometry.from_raw(raw["means"], raw["log_scales"], raw["quats"], raw["opacity_logits"])
        if refine_geometry:
            colors = torch.cat([view_colors(raw["sh"], geom.means, view.camera.center), values], 1)
            bg = torch.cat([background_rgb if background_rgb is not None else torch.zeros(3), torch.zeros(k)])
            out = render_channels(geom, colors, view.camera, bg)
            rgb, rendered = out[..., :3], out[..., 3:]
        else:
            rendered = frozen_render(values, view.camera)
        fi = view.feature_index
        target = targets.get(id(view))
        if target is None:
            target = target_table[fi.clamp(min=0)]
            if cache_targets:
                targets[id(view)] = target
        with torch.profiler.record_function("field_loss"):  # a named region for bench/profile.py
            loss, ce, l2 = field_loss(rendered, view.labels, target, fi >= 0, text, temperature, lambda_2d, lambda_sem)
        if refine_geometry and view.image is not None:
            loss = loss + (rgb - view.image).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        adam.step(opt)  # torch's fused Adam, bit for bit (gaussians/adam.py)
        times.append((time.perf_counter() - t0) * 1000.0)
        losses.append(float(loss.detach())); ces.append(float(ce.detach())); sems.append(float(l2.detach()))
    geometry_out = {n: raw[n].detach() for n in raw} if refine_geometry else None
    return FitResult(values.detach(), losses, ces, sems, float(np.median(times)) if times else 0.0, geometry_out)
