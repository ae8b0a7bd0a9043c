"""The 3D Gaussian model: raw parameters, their activations, and initialisation from SfM points.

Parameters are stored unconstrained, as in 3DGS: log scales (exp -> scale), opacity logits
(sigmoid -> opacity), unnormalised quaternions wxyz (normalised on use) and SH coefficients split
into the DC band and the rest, because the two take different learning rates.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from gaussians.sh import num_sh_coeffs, rgb_to_sh, sh_colors_split

from gaussians.params import GEOMETRY, TRAINED

PARAM_NAMES = TRAINED


def knn_initial_scales(points: np.ndarray, k: int = 3, min_scale: float = 1e-7) -> np.ndarray:
    """Isotropic initial scale per point: sqrt of the mean squared distance to its k nearest others.

    This is the 3DGS initialisation (simple-knn with k = 3): dense regions start with small
    Gaussians, sparse regions with large ones, so the first renders already cover the images.

    points: np.ndarray  # [P, 3]
    returns             # [P] linear scale
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return np.full(len(pts), 0.01)
    kk = min(k, len(pts) - 1)
    from scipy.spatial import cKDTree  # here, not at import: cached runs never need it

    dist, _ = cKDTree(pts).query(pts, k=kk + 1)  # the first neighbour is the point itself
    d2 = np.square(dist[:, 1:]).mean(axis=1)
    return np.sqrt(np.maximum(d2, min_scale ** 2))


TORCH_GRAIN = 32768
"""at::internal::GRAIN_SIZE (torch 2.13): torch splits an elementwise CPU op into one part per
thread, each at least this long."""
REFERENCE_THREADS = 2
"""The thread count whose split every machine reproduces: the 2-core machine the README's tables
come from."""


def reference_pieces(n: int) -> list[tuple[int, int]]:
    """[start, end) of the serial pieces that reproduce torch's REFERENCE_THREADS-thread split of
    an elementwise op over n elements (each piece is one part on any thread count)."""
    if n <= TORCH_GRAIN:
        return [(0, n)]
    parts = min(REFERENCE_THREADS, -(-n // TORCH_GRAIN))
    chunk = -(-n // parts)
    return [(s, min(start + chunk, s + TORCH_GRAIN, n))
            for start in range(0, n, chunk) for s in range(start, min(start + chunk, n), TORCH_GRAIN)]


def _pieces_into(fn, x: Tensor) -> Tensor:
    """fn of x, each reference piece computed on its own into one output tensor (no autograd)."""
    flat = x.reshape(-1)
    out = torch.empty_like(flat)
    for s, e in reference_pieces(flat.numel()):
        fn(flat[s:e], out=out[s:e])
    return out.view(x.shape)


# d fn(x) / dx from (grad, x, fn(x)), as torch's own derivatives compute it (derivatives.yaml:
# exp: grad * result, sigmoid: sigmoid_backward(grad, result), log: grad / self): elementwise
# products and quotients round the same on any split, so one call over the whole tensor equals
# the per-piece backward of the pieces' autograd graph.
_BACKWARDS = {
    torch.exp: lambda g, x, y: g * y,
    torch.sigmoid: lambda g, x, y: torch.ops.aten.sigmoid_backward(g, y),
    torch.log: lambda g, x, y: g / x,
}


class _SplitAsReference(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, fn) -> Tensor:
        y = _pieces_into(fn, x)
        ctx.fn = fn
        ctx.save_for_backward(x, y)
        return y

    @staticmethod
    def backward(ctx, grad: Tensor):
        x, y = ctx.saved_tensors
        return _BACKWARDS[ctx.fn](grad, x, y), None


def split_as_reference(fn, x: Tensor) -> Tensor:
    """fn (an elementwise torch op) of x as torch computes it on REFERENCE_THREADS threads, whatever
    this process's thread count.

    Torch runs each thread's part in SIMD blocks and the part's last few elements through a scalar
    loop, and for sigmoid the two round differently, so which elements get the scalar loop, and so
    a whole fit, depended on the thread count (README, "Artifacts you can trust"). Here each of the
    reference's parts is computed on its own, in serial pieces that start at multiples of
    TORCH_GRAIN from the part's start (a multiple of every SIMD block), so every element takes the
    path it takes on the reference. The pieces are written into one output tensor, and for exp,
    sigmoid and log the gradient is one elementwise op over the whole tensor (no slice and
    concatenation nodes in the training step's graph); any other fn goes through autograd piece
    by piece."""
    n = x.numel()
    if n <= TORCH_GRAIN:  # one part on any thread count
        return fn(x)
    if fn in _BACKWARDS:
        if torch.is_grad_enabled() and x.requires_grad:
            return _SplitAsReference.apply(x, fn)
        return _pieces_into(fn, x)
    flat = x.reshape(-1)
    return torch.cat([fn(flat[s:e]) for s, e in reference_pieces(n)]).view(x.shape)


def activate_scales(log_scales: Tensor) -> Tensor:
    return split_as_reference(torch.exp, log_scales)


def activate_opacities(opacity_logits: Tensor) -> Tensor:
    return split_as_reference(torch.sigmoid, opacity_logits)


def inverse_sigmoid(p: float) -> float:
    return math.log(p / (1.0 - p))


class GaussianModel(torch.nn.Module):
    """N Gaussians with SH colour of up to `max_sh_degree`; `active_sh_degree` is what renders use.

    means           # [N, 3] world
    log_scales      # [N, 3]
    quats           # [N, 4] wxyz, unnormalised
    opacity_logits  # [N]
    sh_dc           # [N, 1, C]
    sh_rest         # [N, K-1, C], K = (max_sh_degree+1)^2
    """

    def __init__(self, means: Tensor, log_scales: Tensor, quats: Tensor, opacity_logits: Tensor,
                 sh_dc: Tensor, sh_rest: Tensor, max_sh_degree: int = 3, active_sh_degree: int = 0):
        super().__init__()
        num_sh_coeffs(max_sh_degree)
        n = means.shape[0]
        shapes = {"means": (n, 3), "log_scales": (n, 3), "quats": (n, 4), "opacity_logits": (n,)}
        for name, t in zip(PARAM_NAMES, (means, log_scales, quats, opacity_logits, sh_dc, sh_rest)):
            if name in shapes and tuple(t.shape) != shapes[name]:
                raise ValueError(f"{name}: expected shape {shapes[name]}, got {tuple(t.shape)}")
            setattr(self, name, torch.nn.Parameter(t.detach().clone().float().contiguous()))
        if self.sh_dc.shape[:2] != (n, 1) or self.sh_rest.shape[:2] != (n, num_sh_coeffs(max_sh_degree) - 1):
            raise ValueError(f"sh_dc/sh_rest: shapes {tuple(self.sh_dc.shape)}/{tuple(self.sh_rest.shape)} "
                             f"do not fit {n} Gaussians of SH degree {max_sh_degree}")
        self.max_sh_degree = max_sh_degree
        self.active_sh_degree = min(active_sh_degree, max_sh_degree)

    # construction -----------------------------------------------------------------------------

    @classmethod
    def from_points(cls, points: np.ndarray, colors: np.ndarray, max_sh_degree: int = 3,
                    init_opacity: float = 0.1, scale_multiplier: float = 1.0) -> "GaussianModel":
        """3DGS initialisation: one isotropic Gaussian per point, kNN scale, DC from the point colour.

        points: np.ndarray  # [P, 3]
        colors: np.ndarray  # [P, 3] u8 or float in 0..1
        """
        pts = np.asarray(points, dtype=np.float32)
        col = np.asarray(colors)
        col = col.astype(np.float32) / 255.0 if col.dtype == np.uint8 else col.astype(np.float32)
        n = len(pts)
        scales = knn_initial_scales(pts) * scale_multiplier
        log_scales = torch.from_numpy(np.log(scales).astype(np.float32))[:, None].repeat(1, 3)
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1.0
        opacity_logits = torch.full((n,), inverse_sigmoid(init_opacity))
        sh_dc = rgb_to_sh(torch.from_numpy(col))[:, None, :]
        sh_rest = torch.zeros(n, num_sh_coeffs(max_sh_degree) - 1, 3)
        return cls(torch.from_numpy(pts), log_scales, quats, opacity_logits, sh_dc, sh_rest, max_sh_degree)

    @classmethod
    def from_arrays(cls, arrays: dict, active_sh_degree: int | None = None) -> "GaussianModel":
        """Rebuild from the splat_rgb artifact arrays (`means`, `log_scales`, `quats`, `opacity_logits`, `sh`)."""
        sh = torch.as_tensor(np.asarray(arrays["sh"]), dtype=torch.float32)  # [N, K, C]
        degree = int(round(math.sqrt(sh.shape[1]))) - 1
        t = {k: torch.as_tensor(np.asarray(arrays[k]), dtype=torch.float32)
             for k in GEOMETRY}
        return cls(t["means"], t["log_scales"], t["quats"], t["opacity_logits"], sh[:, :1], sh[:, 1:],
                   degree, degree if active_sh_degree is None else active_sh_degree)

    # activations ------------------------------------------------------------------------------

    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[0])

    def scales(self) -> Tensor:
        return activate_scales(self.log_scales)  # [N, 3]

    def opacities(self) -> Tensor:
        return activate_opacities(self.opacity_logits)  # [N]

    def unit_quats(self) -> Tensor:
        return torch.nn.functional.normalize(self.quats, dim=-1)  # [N, 4]

    def sh(self) -> Tensor:
        return torch.cat([self.sh_dc, self.sh_rest], dim=1)  # [N, K, C]

    def colors(self, campos: Tensor) -> Tensor:
        """View-dependent colour at the active SH degree, seen from camera centre `campos` [3]."""
        return sh_colors_split(self.active_sh_degree, self.sh_dc, self.sh_rest, self.means, campos)  # [N, C]

    def params_dict(self) -> dict[str, torch.nn.Parameter]:
        return {name: getattr(self, name) for name in PARAM_NAMES}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The artifact layout of splat_rgb (float32)."""
        with torch.no_grad():
            return {
                "means": self.means.detach().cpu().numpy().astype(np.float32),
                "log_scales": self.log_scales.detach().cpu().numpy().astype(np.float32),
                "quats": self.unit_quats().detach().cpu().numpy().astype(np.float32),
                "opacity_logits": self.opacity_logits.detach().cpu().numpy().astype(np.float32),
                "sh": self.sh().detach().cpu().numpy().astype(np.float32),
            }

    def first_nonfinite(self) -> str | None:
        """Name of the first parameter holding NaN or inf, or None.

        One sum per parameter and a single check of the sums (a NaN or inf anywhere makes its sum
        non-finite): every training step calls this, and per-element checks cost 5 ms a step."""
        params = self.params_dict()
        with torch.no_grad():
            # float32 sums (4x cheaper than float64 here): an overflow to inf only sends the check
            # to the exact per-element test below
            sums = torch.stack([p.detach().sum() for p in params.values()])
        if bool(torch.isfinite(sums).all()):
            return None
        for name, p in params.items():
            if not bool(torch.isfinite(p).all()):
                return name
        return None
