"""Adaptive density control of 3DGS: clone, split, prune, opacity reset.

The per-Gaussian tensors live both in the model and in the Adam optimizer (one param group per
tensor, named by `group["name"]`); every operation here edits the two together, so Adam's moment
estimates follow the Gaussians they belong to (new Gaussians start with zero moments). Any extra
per-Gaussian parameter a caller adds (a semantic latent) is carried along by name.

Gradient statistics use the view-space positional gradient in the units of the 3DGS reference
(normalised device coordinates, i.e. the pixel gradient times half the image size), so its
threshold 0.0002 keeps its meaning at any resolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from gaussians.model import activate_opacities, activate_scales, inverse_sigmoid, split_as_reference

# 3DGS trains 30k iterations, densifies from 500 to 15k every 100 and resets opacity every 3k;
# a run of any length keeps these proportions (see DensifySchedule.scaled).
REFERENCE_ITERATIONS = 30_000


@dataclass(frozen=True)
class DensifySchedule:
    """When density control runs, in iterations (0-based, after the optimizer step)."""

    start: int
    stop: int
    interval: int
    opacity_reset_interval: int

    @classmethod
    def scaled(cls, iterations: int, start_frac: float = 500 / REFERENCE_ITERATIONS,
               stop_frac: float = 15_000 / REFERENCE_ITERATIONS, interval_frac: float = 100 / REFERENCE_ITERATIONS,
               reset_frac: float = 3_000 / REFERENCE_ITERATIONS, min_interval: int = 1) -> "DensifySchedule":
        """The 3DGS schedule stretched to `iterations`; a fraction of 0 for reset disables it."""
        interval = max(min_interval, int(round(interval_frac * iterations)))
        reset = int(round(reset_frac * iterations)) if reset_frac > 0 else 0
        if reset:
            reset = max(reset, interval)
        return cls(start=int(round(start_frac * iterations)), stop=int(round(stop_frac * iterations)),
                   interval=interval, opacity_reset_interval=reset)

    def densify_now(self, it: int) -> bool:
        step = it + 1
        return self.start < step <= self.stop and step % self.interval == 0

    def reset_now(self, it: int) -> bool:
        step = it + 1
        return bool(self.opacity_reset_interval) and step <= self.stop and step % self.opacity_reset_interval == 0

    def prune_large_now(self, it: int) -> bool:
        """3DGS prunes world-space giants only once the first opacity reset has happened."""
        return bool(self.opacity_reset_interval) and it + 1 > self.opacity_reset_interval


class GradStats:
    """Running mean of the view-space positional gradient norm, per Gaussian, between densifications."""

    def __init__(self, n: int, device: torch.device | str = "cpu"):
        self.grad_accum = torch.zeros(n, device=device)  # [N]
        self.count = torch.zeros(n, device=device)  # [N]
        self.max_radii = torch.zeros(n, device=device)  # [N] pixels

    def update(self, means2d_grad: Tensor, radii: Tensor, width: int, height: int) -> None:
        """means2d_grad: [N, 2] dL/d(pixel position); radii: [N] or [N, 2] pixels, 0 = not visible."""
        radii = radii.detach()
        if radii.ndim == 2:
            radii = radii.max(dim=-1).values
        visible = radii > 0
        g = means2d_grad.detach().clone()
        g[:, 0] *= width * 0.5
        g[:, 1] *= height * 0.5
        # masked arithmetic rather than boolean indexing (five gathers and scatters a step); adding
        # 0 leaves the invisible entries' bits unchanged, so the result is the same
        self.grad_accum += torch.where(visible, g.norm(dim=-1), 0.0)
        self.count += visible.to(self.count.dtype)
        self.max_radii = torch.where(visible, torch.maximum(self.max_radii, radii.float()), self.max_radii)

    def mean_grad(self) -> Tensor:
        return self.grad_accum / self.count.clamp_min(1)  # [N]


def _replace(model: torch.nn.Module, optimizer: torch.optim.Optimizer, new_values: dict[str, Tensor],
             state_fn) -> None:
    """Swap every named per-Gaussian parameter for `new_values[name]`, mapping Adam state by `state_fn`."""
    for group in optimizer.param_groups:
        name = group["name"]
        old = group["params"][0]
        new = torch.nn.Parameter(new_values[name].contiguous())
        state = optimizer.state.pop(old, None)
        if state:
            for key in ("exp_avg", "exp_avg_sq"):
                state[key] = state_fn(state[key])
            optimizer.state[new] = state
        group["params"][0] = new
        setattr(model, name, new)


def _param_names(optimizer: torch.optim.Optimizer) -> list[str]:
    return [g["name"] for g in optimizer.param_groups]


def prune(model: torch.nn.Module, optimizer: torch.optim.Optimizer, remove: Tensor) -> None:
    """Drop the Gaussians where `remove` [N] bool is set."""
    keep = ~remove
    values = {n: getattr(model, n).detach()[keep] for n in _param_names(optimizer)}
    _replace(model, optimizer, values, lambda s: s[keep])


def append(model: torch.nn.Module, optimizer: torch.optim.Optimizer, extra: dict[str, Tensor]) -> None:
    """Add Gaussians (one tensor per parameter name, same leading count); their Adam moments start at 0."""
    names = _param_names(optimizer)
    m = next(iter(extra.values())).shape[0]
    values = {n: torch.cat([getattr(model, n).detach(), extra[n].to(getattr(model, n).dtype)]) for n in names}
    _replace(model, optimizer, values, lambda s: torch.cat([s, s.new_zeros((m,) + s.shape[1:])]))


def clone(model: torch.nn.Module, optimizer: torch.optim.Optimizer, select: Tensor) -> None:
    """Under-reconstruction: duplicate the selected small Gaussians in place (the gradient moves them apart)."""
    append(model, optimizer, {n: getattr(model, n).detach()[select] for n in _param_names(optimizer)})


def quat_to_rotmat(q: Tensor) -> Tensor:
    """q: [N, 4] wxyz (any norm) -> [N, 3, 3]."""
    q = torch.nn.functional.normalize(q, dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).view(-1, 3, 3)


def _split_samples(model: torch.nn.Module, names: list[str], select: Tensor, n_split: int = 2,
                   generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """The `n_split` samples of each selected Gaussian (split's new rows, sample-major), per name."""
    means = model.means.detach()[select]  # [M, 3]
    scales = activate_scales(model.log_scales.detach()[select])  # [M, 3]
    rot = quat_to_rotmat(model.quats.detach()[select])  # [M, 3, 3]
    noise = torch.randn((n_split,) + means.shape, generator=generator, dtype=means.dtype).to(means.device)  # [S, M, 3]
    offsets = torch.einsum("mij,smj->smi", rot, noise * scales)
    extra = {n: getattr(model, n).detach()[select].repeat((n_split,) + (1,) * (getattr(model, n).ndim - 1))
             for n in names}
    extra["means"] = (means[None] + offsets).reshape(-1, 3)
    extra["log_scales"] = split_as_reference(torch.log, scales / (0.8 * n_split)).repeat(n_split, 1)
    return extra


def split(model: torch.nn.Module, optimizer: torch.optim.Optimizer, select: Tensor, n_split: int = 2,
          generator: torch.Generator | None = None) -> None:
    """Over-reconstruction: replace each selected large Gaussian by `n_split` samples of itself,
    each scaled down by 1 / (0.8 * n_split) as in 3DGS."""
    if not bool(select.any()):
        return
    extra = _split_samples(model, _param_names(optimizer), select, n_split, generator)
    n_before = model.means.shape[0]
    append(model, optimizer, extra)
    remove = torch.zeros(model.means.shape[0], dtype=torch.bool, device=select.device)
    remove[:n_before] = select
    prune(model, optimizer, remove)


def reset_opacity(model: torch.nn.Module, optimizer: torch.optim.Optimizer, max_opacity: float = 0.01) -> None:
    """Clamp every opacity to at most `max_opacity` and zero its Adam moments (3DGS's reset), so
    Gaussians that the images do not need fade out and get pruned."""
    cap = inverse_sigmoid(max_opacity)
    for group in optimizer.param_groups:
        if group["name"] != "opacity_logits":
            continue
        old = group["params"][0]
        new = torch.nn.Parameter(torch.clamp_max(old.detach(), cap).contiguous())
        state = optimizer.state.pop(old, None)
        if state:
            state["exp_avg"] = torch.zeros_like(state["exp_avg"])
            state["exp_avg_sq"] = torch.zeros_like(state["exp_avg_sq"])
            optimizer.state[new] = state
        group["params"][0] = new
        model.opacity_logits = new


@dataclass
class DensifyReport:
    cloned: int
    split: int
    pruned: int
    num_gaussians: int


def densify_and_prune(model: torch.nn.Module, optimizer: torch.optim.Optimizer, stats: GradStats,
                      grad_threshold: float, extent: float, percent_dense: float = 0.01,
                      min_opacity: float = 0.005, prune_large: bool = False, max_world_size: float = 0.1,
                      max_screen_size: float = 0.0, max_gaussians: int = 0,
                      generator: torch.Generator | None = None) -> DensifyReport:
    """One round of 3DGS density control.

    Gaussians whose mean view-space gradient exceeds `grad_threshold` are cloned when small
    (largest scale <= percent_dense * extent) and split when large. Then those with opacity below
    `min_opacity` are pruned, and, when `prune_large`, those larger than `max_world_size * extent`
    in the world or `max_screen_size` pixels on screen (0 = no screen test). `max_gaussians` (0 = no
    cap) keeps the highest-gradient candidates when growth would exceed it.

    The result is that of `clone`, `split` and `prune` applied in turn (`densify_and_prune_stepwise`,
    the reference the tests compare with, bit for bit), built in one pass: each per-Gaussian tensor
    and Adam moment is gathered once instead of copied four times (the stepwise rounds cost ~47 ms
    each at 40k Gaussians, ~3 s of the demo's fit).
    """
    grads = stats.mean_grad()
    n0 = model.means.shape[0]
    to_clone, to_split = _candidates(model, grads, grad_threshold, extent, percent_dense, max_gaussians)
    n_clone, n_split = int(to_clone.sum()), int(to_split.sum())
    names = _param_names(optimizer)
    # after clone and split the Gaussians are [kept originals, clones, split samples]: the split
    # originals are gone, each split Gaussian is 2 samples (split's order)
    src = torch.cat([torch.nonzero(~to_split).squeeze(1), torch.nonzero(to_clone).squeeze(1)])  # rows of the first two blocks
    samples = _split_samples(model, names, to_split, generator=generator) if n_split else {}
    n_samples = 2 * n_split

    def column(name: str) -> Tensor:  # one parameter after clone + split, before pruning
        t = getattr(model, name).detach()[src]
        return torch.cat([t, samples[name].to(t.dtype)]) if n_samples else t

    remove = activate_opacities(column("opacity_logits")) < min_opacity
    if prune_large:
        remove |= activate_scales(column("log_scales")).max(dim=-1).values > max_world_size * extent
        if max_screen_size > 0:
            # radii are known only for the Gaussians that existed before this round: the unsplit
            # originals come first; new Gaussians have no radius yet
            radii = stats.max_radii.new_zeros(src.shape[0] + n_samples)
            radii[: n0 - n_split] = stats.max_radii[~to_split]
            remove |= radii > max_screen_size
    # never prune everything: an empty model cannot render or learn
    if bool(remove.all()):
        remove[torch.argmax(column("opacity_logits"))] = False
    n_pruned = int(remove.sum())
    keep = ~remove
    keep_src, keep_samples = keep[: src.shape[0]], keep[src.shape[0]:]
    rows = src[keep_src]
    n_old = int(keep_src[: n0 - n_split].sum())  # kept originals: the only rows with Adam moments
    n_new = rows.shape[0] - n_old + int(keep_samples.sum())
    old_rows = rows[:n_old]
    values = {}
    for name in names:
        p = getattr(model, name).detach()
        parts = [p[rows]]
        if n_samples:
            parts.append(samples[name].to(p.dtype)[keep_samples])
        values[name] = torch.cat(parts) if len(parts) > 1 else parts[0]
    _replace(model, optimizer, values, lambda s: torch.cat([s[old_rows], s.new_zeros((n_new,) + s.shape[1:])]))
    return DensifyReport(cloned=n_clone, split=n_split, pruned=n_pruned, num_gaussians=int(model.means.shape[0]))


def _candidates(model: torch.nn.Module, grads: Tensor, grad_threshold: float, extent: float, percent_dense: float,
                max_gaussians: int) -> tuple[Tensor, Tensor]:
    """(to_clone, to_split) [N] bool: the densification candidates, capped by `max_gaussians`."""
    n0 = model.means.shape[0]
    max_scale = activate_scales(model.log_scales.detach()).max(dim=-1).values  # [N]
    candidates = grads >= grad_threshold
    if max_gaussians:
        budget = max(0, max_gaussians - n0)
        if int(candidates.sum()) > budget:
            order = torch.argsort(torch.where(candidates, grads, torch.full_like(grads, -1.0)), descending=True)
            capped = torch.zeros_like(candidates)
            capped[order[:budget]] = True
            candidates = candidates & capped
    small = max_scale <= percent_dense * extent
    return candidates & small, candidates & ~small


def densify_and_prune_stepwise(model: torch.nn.Module, optimizer: torch.optim.Optimizer, stats: GradStats,
                               grad_threshold: float, extent: float, percent_dense: float = 0.01,
                               min_opacity: float = 0.005, prune_large: bool = False, max_world_size: float = 0.1,
                               max_screen_size: float = 0.0, max_gaussians: int = 0,
                               generator: torch.Generator | None = None) -> DensifyReport:
    """`densify_and_prune` as the 3DGS reference writes it: clone, then split, then prune, each
    rebuilding every tensor (the reference of the one-pass version, tests/gaussians/test_densify.py)."""
    grads = stats.mean_grad()
    n0 = model.means.shape[0]
    to_clone, to_split = _candidates(model, grads, grad_threshold, extent, percent_dense, max_gaussians)
    n_clone, n_split = int(to_clone.sum()), int(to_split.sum())
    clone(model, optimizer, to_clone)
    # cloned Gaussians are appended, so the split mask gets False for them
    split(model, optimizer, torch.cat([to_split, to_split.new_zeros(n_clone)]), generator=generator)

    remove = activate_opacities(model.opacity_logits.detach()) < min_opacity
    if prune_large:
        remove |= activate_scales(model.log_scales.detach()).max(dim=-1).values > max_world_size * extent
        if max_screen_size > 0:
            radii = stats.max_radii.new_zeros(model.means.shape[0])
            radii[: n0 - n_split] = stats.max_radii[~to_split]
            remove |= radii > max_screen_size
    if bool(remove.all()):
        remove[torch.argmax(model.opacity_logits.detach())] = False
    n_pruned = int(remove.sum())
    prune(model, optimizer, remove)
    return DensifyReport(cloned=n_clone, split=n_split, pruned=n_pruned, num_gaussians=int(model.means.shape[0]))


def camera_extent(camera_centers: Tensor) -> float:
    """3DGS's scene scale: 1.1 x the largest distance of a camera centre from their mean.

    camera_centers: Tensor  # [V, 3]
    """
    c = camera_centers.double()
    radius = float((c - c.mean(dim=0)).norm(dim=-1).max()) * 1.1
    return radius if radius > 0 and math.isfinite(radius) else 1.0
