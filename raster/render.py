"""`render`: projection, then one of the rasterisers, then background and expected depth."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from torch import Tensor

from raster.project import EPS2D, project
from raster.reference import rasterize_dense, rasterize_torch_tiles

BACKENDS = ("auto", "cpu", "reference", "gsplat", "torch")


@dataclass
class RenderResult:
    image: Tensor  # [H, W, C]
    alpha: Tensor  # [H, W]
    depth: Tensor  # [H, W]
    means2d: Tensor  # [N, 2]
    radii: Tensor  # [N] int32


@functools.cache
def _gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def _check(name: str, t: Tensor, shape: tuple) -> None:
    if not isinstance(t, Tensor):
        raise ValueError(f"raster.render: {name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"raster.render: {name} must have shape {want}, got {list(t.shape)}")


def render(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, C]
    viewmat: Tensor,  # [4, 4]
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    background: Tensor | None = None,  # [C]
    near: float = 0.01,
    backend: str = "auto",
) -> RenderResult:
    """Render N Gaussians into an H x W image with C channels (see the package docstring)."""
    N = means.shape[0] if isinstance(means, Tensor) and means.dim() == 2 else None
    _check("means", means, (None, 3))
    _check("quats", quats, (N, 4))
    _check("scales", scales, (N, 3))
    _check("opacities", opacities, (N,))
    _check("colors", colors, (N, None))
    _check("viewmat", viewmat, (4, 4))
    _check("K", K, (3, 3))
    C = colors.shape[1]
    if C < 1:
        raise ValueError("raster.render: colors must have at least one channel, got shape [N, 0]")
    if background is not None:
        _check("background", background, (C,))
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"raster.render: width and height must be positive, got {width}x{height}")
    if backend not in BACKENDS:
        raise ValueError(f"raster.render: backend must be one of {BACKENDS}, got {backend!r}")
    width, height = int(width), int(height)
    if backend == "auto":
        backend = "gsplat" if means.is_cuda and _gsplat_available() else "cpu"
    if backend == "gsplat":
        return _render_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height, background, near)

    proj = project(means, quats, scales, viewmat, K, width, height, near=near)
    if proj.means2d.requires_grad:
        proj.means2d.retain_grad()
    if backend == "cpu" and not means.is_cuda:
        from raster import _ext

        if _ext.module() is not None:  # the whole head in one autograd node, same arithmetic
            image, alpha, depth = _ext.composite_tiles(proj.means2d, proj.conics, opacities, colors, proj.depths,
                                                       proj.radii, proj.tile_rect, width, height, background)
            return RenderResult(image=image, alpha=alpha, depth=depth, means2d=proj.means2d, radii=proj.radii)
    features = torch.cat([colors, proj.depths[:, None]], dim=1)  # depth rides along as channel C
    args = (proj.means2d, proj.conics, opacities, features, proj.depths, proj.radii, proj.tile_rect, width, height)
    if backend == "reference":
        out, t_final = rasterize_dense(*args)
    elif backend == "torch":
        out, t_final = rasterize_torch_tiles(*args)
    else:
        from raster import _ext

        out, t_final = _ext.rasterize_tiles(*args)
    alpha = 1 - t_final
    image = out[..., :C]
    if background is not None:
        image = image + t_final[..., None] * background
    depth = out[..., C] / alpha.clamp(min=1e-10)
    return RenderResult(image=image, alpha=alpha, depth=depth, means2d=proj.means2d, radii=proj.radii)


def _render_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height, background, near):
    try:
        from gsplat import rasterization
    except Exception as err:
        raise ValueError(f"raster.render: backend 'gsplat' needs the gsplat package ({err})") from err
    if not means.is_cuda:
        raise ValueError("raster.render: backend 'gsplat' needs CUDA tensors")
    # gsplat puts pixel centres at (u + 0.5, v + 0.5); ours are at (u, v)
    K_gs = K.clone()
    K_gs[0, 2] = K_gs[0, 2] + 0.5
    K_gs[1, 2] = K_gs[1, 2] + 0.5
    colors_out, alphas, meta = rasterization(
        means=means,
        quats=quats,
        scales=scales,
        opacities=opacities,
        colors=colors,
        viewmats=viewmat[None],
        Ks=K_gs[None],
        width=width,
        height=height,
        near_plane=near,
        eps2d=EPS2D,
        packed=False,
        tile_size=16,
        render_mode="RGB+ED",
        rasterize_mode="classic",
    )
    C = colors.shape[1]
    alpha = alphas[0, ..., 0]
    image = colors_out[0, ..., :C]
    if background is not None:
        image = image + (1 - alpha)[..., None] * background
    depth = colors_out[0, ..., C]
    means2d = _means2d_mirror(meta["means2d"])
    radii = meta["radii"][0]
    if radii.dim() == 2:  # newer gsplat gives per-axis radii
        radii = radii.max(dim=-1).values
    return RenderResult(image=image, alpha=alpha, depth=depth, means2d=means2d, radii=radii.int())


def _means2d_mirror(means2d_gs: Tensor) -> Tensor:  # [1, N, 2] in gsplat's pixel convention
    """An [N, 2] tensor in our convention whose .grad receives gsplat's means2d gradient, so callers
    read the densification gradient the same way on every backend."""
    mirror = (means2d_gs.detach()[0] - 0.5).requires_grad_(means2d_gs.requires_grad)
    if means2d_gs.requires_grad:

        def copy_grad(grad: Tensor) -> None:
            g = grad[0].detach()
            mirror.grad = g.clone() if mirror.grad is None else mirror.grad + g

        means2d_gs.register_hook(copy_grad)
    return mirror
