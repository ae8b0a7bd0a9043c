"""Real spherical harmonics up to degree 3, in the 3DGS convention.

The basis and its signs are those of the 3DGS reference rasteriser (and of gsplat and the PLY
files common viewers read): a colour is `sum_k Y_k(d) * sh_k + 0.5`, clamped below at 0, where
`d` is the unit direction from the camera centre to the Gaussian. The +0.5 offset makes an
all-zero SH a mid-grey, which is why `rgb_to_sh` subtracts it.
"""

from __future__ import annotations

import torch
from torch import Tensor

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
      -0.4570457994644658, 1.445305721320277, -0.5900435899266435)

MAX_DEGREE = 3


def num_sh_coeffs(degree: int) -> int:
    """Number of SH coefficients per channel for bands 0..degree."""
    if not 0 <= degree <= MAX_DEGREE:
        raise ValueError(f"sh degree must be in 0..{MAX_DEGREE}, got {degree}")
    return (degree + 1) ** 2


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """The real SH basis at unit directions.

    dirs: Tensor  # [..., 3], unit length
    returns       # [..., (degree+1)^2]
    """
    num_sh_coeffs(degree)
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [C2[0] * xy, C2[1] * yz, C2[2] * (2.0 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
        if degree >= 3:
            out += [
                C3[0] * y * (3.0 * xx - yy),
                C3[1] * xy * z,
                C3[2] * y * (4.0 * zz - xx - yy),
                C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
                C3[4] * x * (4.0 * zz - xx - yy),
                C3[5] * z * (xx - yy),
                C3[6] * x * (xx - 3.0 * yy),
            ]
    return torch.stack(out, dim=-1)


def eval_sh(degree: int, sh: Tensor, dirs: Tensor) -> Tensor:
    """Raw SH value (no +0.5 offset, no clamp) for each Gaussian and channel.

    Only the first (degree+1)^2 coefficients are used, so a model holding degree-3 coefficients
    can be evaluated at a lower active degree while the schedule raises it.

    sh: Tensor    # [N, K, C], K >= (degree+1)^2
    dirs: Tensor  # [N, 3], need not be normalised
    returns       # [N, C]
    """
    k = num_sh_coeffs(degree)
    if sh.shape[-2] < k:
        raise ValueError(f"sh has {sh.shape[-2]} coefficients, degree {degree} needs {k}")
    dirs = torch.nn.functional.normalize(dirs, dim=-1)
    basis = sh_basis(degree, dirs)  # [N, k]
    # a broadcast product and a sum: einsum would batch N tiny matrix products, several times slower
    return (basis[..., None] * sh[..., :k, :]).sum(dim=-2)


def eval_sh_split(degree: int, sh_dc: Tensor, sh_rest: Tensor, dirs: Tensor) -> Tensor:
    """`eval_sh` of the coefficients held as DC [N, 1, C] and the rest [N, K-1, C], without
    concatenating them (the model keeps the two apart: they have their own learning rates)."""
    if degree == 0:
        return C0 * sh_dc[:, 0, :]
    k = num_sh_coeffs(degree)
    if sh_rest.shape[-2] < k - 1:
        raise ValueError(f"sh has {sh_rest.shape[-2] + 1} coefficients, degree {degree} needs {k}")
    basis = sh_basis(degree, torch.nn.functional.normalize(dirs, dim=-1))  # [N, k]
    return C0 * sh_dc[:, 0, :] + (basis[:, 1:, None] * sh_rest[:, : k - 1, :]).sum(dim=-2)


class _SHColorsExt(torch.autograd.Function):
    @staticmethod
    def forward(ctx, degree, means, campos, sh_dc, sh_rest):
        args = [t.contiguous() for t in (means, campos, sh_dc, sh_rest)]  # forward records no graph: no detach
        colours = torch.ops.econsg_sh.forward(degree, *args)
        ctx.save_for_backward(*args, colours)  # the colours give the backward its clamp (no recomputed sums)
        ctx.degree = degree
        return colours

    @staticmethod
    def backward(ctx, g_out):
        *args, colours = ctx.saved_tensors
        g_means, g_dc, g_rest = torch.ops.econsg_sh.backward(ctx.degree, *args, g_out.contiguous(), colours)
        return None, g_means, None, g_dc, g_rest


def _ext_available() -> bool:
    try:
        from raster import _ext  # noqa: PLC0415 — the extension is built and loaded on first use
    except ImportError:
        return False
    return _ext.module() is not None and hasattr(torch.ops, "econsg_sh")


def sh_colors_split(degree: int, sh_dc: Tensor, sh_rest: Tensor, means: Tensor, campos: Tensor) -> Tensor:
    """`sh_colors` of coefficients held as DC [N, 1, C] and the rest [N, K-1, C].

    On CPU tensors it runs the C++ kernel of the extension (raster/csrc/sh.cpp: same basis, exact
    backward to the coefficients and the means), else `eval_sh_split` under autograd.
    """
    same = sh_dc.dtype == sh_rest.dtype == means.dtype == campos.dtype
    if (not means.is_cuda and same and means.dtype in (torch.float32, torch.float64) and not campos.requires_grad
            and sh_dc.shape[-1] <= 64 and _ext_available()):
        if sh_rest.shape[-2] < num_sh_coeffs(degree) - 1:
            raise ValueError(f"sh has {sh_rest.shape[-2] + 1} coefficients, degree {degree} needs {num_sh_coeffs(degree)}")
        return _SHColorsExt.apply(int(degree), means, campos, sh_dc, sh_rest)
    return torch.clamp_min(eval_sh_split(degree, sh_dc, sh_rest, means - campos) + 0.5, 0.0)


def sh_colors(degree: int, sh: Tensor, means: Tensor, campos: Tensor) -> Tensor:
    """View-dependent colour as the 3DGS rasteriser computes it: SH + 0.5, clamped at 0.

    sh: Tensor      # [N, K, C]
    means: Tensor   # [N, 3] world
    campos: Tensor  # [3] camera centre, world
    returns         # [N, C]
    """
    return torch.clamp_min(eval_sh(degree, sh, means - campos) + 0.5, 0.0)


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """DC coefficient whose degree-0 colour is `rgb` (in 0..1)."""
    return (rgb - 0.5) / C0


def sh_to_rgb(dc: Tensor) -> Tensor:
    """Degree-0 colour of a DC coefficient (before the clamp)."""
    return dc * C0 + 0.5
