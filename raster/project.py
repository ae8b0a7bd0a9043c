"""EWA projection of 3D Gaussians to screen space (Zwicker et al. 2001, as used by 3DGS).

`project_torch` is plain PyTorch, so autograd carries gradients from the 2D quantities back to
means, quats and scales; it is the reference. `project` runs the same arithmetic per Gaussian in
the C++ extension (raster/csrc/project.cpp, forward and exact backward) on CPU tensors when the
extension is built and the camera needs no gradient, else `project_torch`. Every rasteriser path
(dense reference, torch tiles, C++ tiles, gsplat aside) starts from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

TILE = 16
EPS2D = 0.3  # px^2 low-pass added to the 2D covariance diagonal (3DGS anti-aliasing dilation)


@dataclass
class Projection:
    means2d: Tensor  # [N, 2] pixels, (u, v); pixel (row v, col u) has its centre at (u, v)
    conics: Tensor  # [N, 3] (a, b, c) of the inverse 2D covariance [[a, b], [b, c]]
    depths: Tensor  # [N] camera-space z
    radii: Tensor  # [N] int32, 3-sigma radius in pixels, 0 = culled
    tile_rect: Tensor  # [N, 4] int32 (tx0, tx1, ty0, ty1), inclusive tile ranges; meaningless where radii == 0


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [N, 3, 3] from quaternions [N, 4] (w, x, y, z), normalised here."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*quats.shape[:-1], 3, 3)


def _rotation_columns(quats: Tensor) -> list[list[Tensor]]:
    """The rotation of quats [N, 4] as nested lists r[i][j] of [N] tensors (see quat_to_rotmat)."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return [
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
    ]


def project_torch(means: Tensor, quats: Tensor, scales: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int,
                  near: float = 0.01) -> Projection:
    """The reference projection in plain PyTorch (autograd gives every gradient); arguments as `project`."""
    R = viewmat[:3, :3]
    t = viewmat[:3, 3]
    p_cam = means @ R.T + t  # [N, 3]
    x, y, z = p_cam.unbind(-1)
    valid = z > near
    # culled Gaussians keep finite values so autograd never sees 0 * inf
    z_safe = torch.where(valid, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * x / z_safe + cx
    v = fy * y / z_safe + cy
    means2d = torch.stack([u, v], dim=-1)

    # the Jacobian is evaluated at a point clamped to 1.3x the field of view, as 3DGS/gsplat do,
    # so Gaussians far off-screen do not get huge, useless footprints
    tan_fovx = 0.5 * width / fx
    tan_fovy = 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = z_safe * torch.minimum(torch.maximum(x / z_safe, -lim_x_neg), lim_x_pos)
    ty = z_safe * torch.minimum(torch.maximum(y / z_safe, -lim_y_neg), lim_y_pos)
    # Sigma' = (J W R S)(J W R S)^T, written out on [N] columns: on 20k Gaussians this is
    # several times faster (forward and backward) than batched 3x3 matrix products
    inv_z = 1.0 / z_safe
    jx, jx_z = fx * inv_z, fx * tx * inv_z * inv_z  # J[0] = (jx, 0, -jx_z)
    jy, jy_z = fy * inv_z, fy * ty * inv_z * inv_z  # J[1] = (0, jy, -jy_z)
    jw0 = [jx * R[0, k] - jx_z * R[2, k] for k in range(3)]  # row 0 of J W
    jw1 = [jy * R[1, k] - jy_z * R[2, k] for k in range(3)]
    rot = _rotation_columns(quats)
    u0, u1 = [], []  # rows of J W R S
    for j, s_j in enumerate(scales.unbind(-1)):
        u0.append(s_j * (jw0[0] * rot[0][j] + jw0[1] * rot[1][j] + jw0[2] * rot[2][j]))
        u1.append(s_j * (jw1[0] * rot[0][j] + jw1[1] * rot[1][j] + jw1[2] * rot[2][j]))
    a = u0[0] * u0[0] + u0[1] * u0[1] + u0[2] * u0[2] + EPS2D
    b = u0[0] * u1[0] + u0[1] * u1[1] + u0[2] * u1[2]
    c = u1[0] * u1[0] + u1[1] * u1[1] + u1[2] * u1[2] + EPS2D
    det = a * c - b * b
    valid = valid & (det > 0)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=-1)

    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        radius = torch.ceil(3.0 * torch.sqrt(lam.clamp(min=0)))
        radius = torch.where(valid, radius, torch.zeros_like(radius))
        ud, vd = u.detach(), v.detach()
        on_screen = (ud + radius >= 0) & (ud - radius <= width - 1) & (vd + radius >= 0) & (vd - radius <= height - 1)
        radius = torch.where(on_screen & (radius > 0), radius, torch.zeros_like(radius))
        n_tx = math.ceil(width / TILE)
        n_ty = math.ceil(height / TILE)
        # tile t holds pixel centres [16 t, 16 t + 15]; a Gaussian reaches pixels within [m - r, m + r]
        tx0 = torch.ceil((ud - radius - (TILE - 1)) / TILE).clamp(0, n_tx - 1)
        tx1 = torch.floor((ud + radius) / TILE).clamp(0, n_tx - 1)
        ty0 = torch.ceil((vd - radius - (TILE - 1)) / TILE).clamp(0, n_ty - 1)
        ty1 = torch.floor((vd + radius) / TILE).clamp(0, n_ty - 1)
        tile_rect = torch.stack([tx0, tx1, ty0, ty1], dim=-1).to(torch.int32)
        radii = radius.to(torch.int32)
    return Projection(means2d=means2d, conics=conics, depths=z, radii=radii, tile_rect=tile_rect)


class _ProjectExt(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, viewmat, K, width, height, near):
        ops = torch.ops.econsg_project
        means, quats, scales = (t.detach().contiguous() for t in (means, quats, scales))
        viewmat, K = viewmat.detach(), K.detach()
        means2d, conics, depths, radii, rect = ops.forward(means, quats, scales, viewmat, K, width, height, near)
        ctx.save_for_backward(means, quats, scales, viewmat, K)
        ctx.args = (width, height, near)
        ctx.mark_non_differentiable(radii, rect)
        return means2d, conics, depths, radii, rect

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _g_radii, _g_rect):
        means, quats, scales, viewmat, K = ctx.saved_tensors
        width, height, near = ctx.args
        zeros = lambda g, like: torch.zeros_like(like) if g is None else g  # noqa: E731
        n = means.shape[0]
        g_means, g_quats, g_scales = torch.ops.econsg_project.backward(
            means, quats, scales, viewmat, K, width, height, near,
            zeros(g_means2d, means.new_empty(n, 2)), zeros(g_conics, means.new_empty(n, 3)),
            zeros(g_depths, means.new_empty(n)),
        )
        return g_means, g_quats, g_scales, None, None, None, None, None


def _ext_available() -> bool:
    from raster import _ext  # noqa: PLC0415 — building/loading the extension is lazy

    return _ext.module() is not None and hasattr(torch.ops, "econsg_project")


def project(
    means: Tensor,  # [N, 3] world
    quats: Tensor,  # [N, 4] wxyz
    scales: Tensor,  # [N, 3] linear
    viewmat: Tensor,  # [4, 4] world -> camera (OpenCV)
    K: Tensor,  # [3, 3]
    width: int,
    height: int,
    near: float = 0.01,
) -> Projection:
    """EWA projection (see `project_torch`); the C++ path where it applies, same values and gradients.

    Culled Gaussians (radii 0) get the placeholder values of `project_torch` and, on the C++
    path, a zero gradient (the rasterisers never read them).
    """
    use_ext = (
        not means.is_cuda
        and means.dtype in (torch.float32, torch.float64)
        and quats.dtype == means.dtype and scales.dtype == means.dtype
        and not viewmat.requires_grad and not K.requires_grad
        and _ext_available()
    )
    if not use_ext:
        return project_torch(means, quats, scales, viewmat, K, width, height, near=near)
    means2d, conics, depths, radii, rect = _ProjectExt.apply(means, quats, scales, viewmat, K, int(width), int(height),
                                                             float(near))
    return Projection(means2d=means2d, conics=conics, depths=depths, radii=radii, tile_rect=rect)
