"""Dense reference rasteriser: every visible Gaussian against every pixel, plain PyTorch autograd.

It applies exactly the rules of the tile rasterisers (a Gaussian reaches only the 16x16 tiles its
3-sigma rectangle touches; depth order; alpha = min(0.99, o * exp(power)); alpha < 1/255 skipped;
a pixel stops before the Gaussian that would take its transmittance below 1e-4), so the fast
paths can be held to it value for value and gradient for gradient. Memory is O(pixels x N):
small sizes only.
"""

from __future__ import annotations

import torch
from torch import Tensor

from raster.project import TILE

ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4


def composite(
    means2d: Tensor,  # [n, 2] depth-sorted Gaussians that may reach these pixels
    conics: Tensor,  # [n, 3]
    opacities: Tensor,  # [n]
    features: Tensor,  # [n, D]
    pix: Tensor,  # [P, 2] pixel centres (u, v)
    reach: Tensor,  # [P, n] bool, Gaussian j is in the tile list of pixel p
) -> tuple[Tensor, Tensor]:
    """Front-to-back compositing with the 3DGS rules -> (features [P, D], T_final [P])."""
    d = means2d[None, :, :] - pix[:, None, :]  # [P, n, 2]
    dx, dy = d[..., 0], d[..., 1]
    a, b, c = conics[:, 0], conics[:, 1], conics[:, 2]
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    reach = reach & (power <= 0)
    power = torch.where(reach, power, torch.full_like(power, -torch.inf))
    alpha = torch.clamp(opacities[None, :] * torch.exp(power), max=ALPHA_MAX)
    alpha = torch.where(alpha >= ALPHA_MIN, alpha, torch.zeros_like(alpha))
    with torch.no_grad():
        # transmittance after each Gaussian only falls, so "still above T_MIN" is a prefix
        alive = torch.cumprod(1 - alpha, dim=1) >= T_MIN
    alpha = torch.where(alive, alpha, torch.zeros_like(alpha))
    one_minus = 1 - alpha
    trans = torch.cumprod(one_minus, dim=1)  # [P, n] transmittance after each Gaussian
    trans_before = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], dim=1)
    weights = alpha * trans_before
    out = weights @ features
    t_final = trans[:, -1] if trans.shape[1] > 0 else torch.ones(pix.shape[0], dtype=pix.dtype, device=pix.device)
    return out, t_final


def _visible_sorted(depths: Tensor, radii: Tensor) -> Tensor:
    visible = torch.nonzero(radii > 0).squeeze(1)
    order = torch.argsort(depths.detach()[visible], stable=True)
    return visible[order]


def pixel_grid(width: int, height: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device), torch.arange(width, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([u, v], dim=-1).reshape(-1, 2)


def rasterize_dense(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    features: Tensor,  # [N, D]
    depths: Tensor,  # [N] sort key
    radii: Tensor,  # [N] int, 0 = culled
    tile_rect: Tensor,  # [N, 4] int (tx0, tx1, ty0, ty1) inclusive
    width: int,
    height: int,
) -> tuple[Tensor, Tensor]:
    """-> (features [H, W, D], T_final [H, W])."""
    idx = _visible_sorted(depths, radii)
    pix = pixel_grid(width, height, means2d.dtype, means2d.device)
    tu = (pix[:, 0] // TILE).long()[:, None]
    tv = (pix[:, 1] // TILE).long()[:, None]
    r = tile_rect[idx].long()
    reach = (tu >= r[:, 0]) & (tu <= r[:, 1]) & (tv >= r[:, 2]) & (tv <= r[:, 3])
    out, t_final = composite(means2d[idx], conics[idx], opacities[idx], features[idx], pix, reach)
    return out.reshape(height, width, -1), t_final.reshape(height, width)


def rasterize_torch_tiles(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    features: Tensor,  # [N, D]
    depths: Tensor,  # [N]
    radii: Tensor,  # [N]
    tile_rect: Tensor,  # [N, 4]
    width: int,
    height: int,
) -> tuple[Tensor, Tensor]:
    """The same compositing tile by tile (per-tile depth-sorted lists); the fallback when the C++
    extension cannot be built. Autograd gradients."""
    idx = _visible_sorted(depths, radii)
    r = tile_rect[idx].long()
    D = features.shape[1]
    n_tx = (width + TILE - 1) // TILE
    n_ty = (height + TILE - 1) // TILE
    rows = []
    t_rows = []
    for ty in range(n_ty):
        y0, y1 = ty * TILE, min(height, (ty + 1) * TILE)
        in_row = idx[(r[:, 2] <= ty) & (r[:, 3] >= ty)]
        r_row = tile_rect[in_row].long()
        cols, t_cols = [], []
        for tx in range(n_tx):
            x0, x1 = tx * TILE, min(width, (tx + 1) * TILE)
            g = in_row[(r_row[:, 0] <= tx) & (r_row[:, 1] >= tx)]
            v, u = torch.meshgrid(
                torch.arange(y0, y1, dtype=means2d.dtype, device=means2d.device),
                torch.arange(x0, x1, dtype=means2d.dtype, device=means2d.device),
                indexing="ij",
            )
            pix = torch.stack([u, v], dim=-1).reshape(-1, 2)
            reach = torch.ones(pix.shape[0], g.numel(), dtype=torch.bool, device=means2d.device)
            out, t_final = composite(means2d[g], conics[g], opacities[g], features[g], pix, reach)
            cols.append(out.reshape(y1 - y0, x1 - x0, D))
            t_cols.append(t_final.reshape(y1 - y0, x1 - x0))
        rows.append(torch.cat(cols, dim=1))
        t_rows.append(torch.cat(t_cols, dim=1))
    return torch.cat(rows, dim=0), torch.cat(t_rows, dim=0)
