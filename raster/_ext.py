"""The C++ tile rasteriser: build-on-first-use loader and its autograd.Function.

Build with `python -m raster.build` (what `make` calls); the library lands in
build/raster_ext/<cpu tag>/ and registers torch.ops.econsg_raster.{forward,backward} (the tile rasteriser) and
torch.ops.econsg_project.{forward,backward} (the EWA projection, raster/project.py),
torch.ops.econsg_sh.{forward,backward} (SH colours, gaussians/sh.py) and
torch.ops.econsg_losses (the fused photometric loss, gaussians/losses.py).
If the compiler is missing or the build fails, `rasterize_tiles` falls back to the PyTorch tile
rasteriser after a one-line warning.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
import platform
import time
import warnings

import torch
from torch import Tensor

from raster.reference import rasterize_torch_tiles

ROOT = pathlib.Path(__file__).resolve().parent.parent
# Literals, read by the cache keys without importing this module (pipeline/keys.py): every stage
# whose code reaches this module has these sources and flags in its key.
NATIVE_SOURCES = ("csrc/rasterize.cpp", "csrc/losses.cpp", "csrc/project.cpp", "csrc/sh.cpp", "csrc/threads.h", "csrc/simd.h")
NATIVE_FLAGS = ("-O3", "-march=native", "-pthread")
NATIVE_LDFLAGS = ("-pthread",)
SOURCES = [ROOT / "raster" / s for s in NATIVE_SOURCES if s.endswith(".cpp")]
NAME = "econsg_raster_ext"


def _cpu_tag() -> str:
    """Names the build after the CPU's features: it is compiled with -march=native, so a build
    directory carried to another machine must not be reused there."""
    flags = platform.machine()
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags += line
                break
    except OSError:
        flags += platform.processor()
    return hashlib.sha1(f"{flags} torch {torch.__version__}".encode()).hexdigest()[:10]


def _sources_tag() -> str:
    """Hash of every file in raster/csrc (sources and headers): torch rebuilds when a listed
    source changes, but not when only a header does, so a changed header gets a fresh directory."""
    h = hashlib.sha1()
    for path in sorted((ROOT / "raster" / "csrc").iterdir()):
        if path.suffix in (".cpp", ".h"):
            h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:8]


BUILD_DIR = ROOT / "build" / "raster_ext" / f"{_cpu_tag()}-{_sources_tag()}"


def build(verbose: bool = False):
    """Compile (or load the cached build of) the extension module; raises on failure."""
    from torch.utils.cpp_extension import load

    BUILD_DIR.mkdir(parents=True, exist_ok=True)
    lock = BUILD_DIR / "lock"
    if lock.exists() and time.time() - lock.stat().st_mtime > 600:
        lock.unlink(missing_ok=True)  # left by a build that was killed; torch would wait forever
    load(
        name=NAME,
        sources=[str(s) for s in SOURCES],
        build_directory=str(BUILD_DIR),
        extra_cflags=list(NATIVE_FLAGS),
        extra_ldflags=list(NATIVE_LDFLAGS),
        is_python_module=False,
        verbose=verbose,
    )
    return torch.ops.econsg_raster


@functools.cache
def module():
    """The loaded extension, or None (with one warning) when it cannot be built."""
    if os.environ.get("ECONSG_RASTER_NO_EXT"):
        return None
    try:
        return build()
    except Exception as err:  # any build failure falls back to the torch tiles
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        warnings.warn(f"raster: C++ extension unavailable ({first}); using the slower PyTorch tile rasteriser", stacklevel=2)
        return None


class _RasterizeTiles(torch.autograd.Function):
    """`binning`: None, or `ext.bin`'s (offsets, ids, boxes) for these same projected Gaussians and
    this size (a caller rendering fixed geometry many times bins once: semantic/rendering.py)."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, tile_rect, order, width, height, binning=None):
        ext = module()
        means2d, conics, opacities, features = (t.detach().contiguous() for t in (means2d, conics, opacities, features))
        if binning is None:
            out, t_final, n_contrib, tile_offsets, tile_ids, boxes = ext.forward(
                means2d, conics, opacities, features, tile_rect, order, width, height
            )
        else:
            tile_offsets, tile_ids, boxes = binning
            out, t_final, n_contrib = ext.forward_binned(
                means2d, conics, opacities, features, tile_offsets, tile_ids, boxes, width, height
            )
        ctx.save_for_backward(means2d, conics, opacities, features, tile_offsets, tile_ids, boxes, t_final, n_contrib)
        ctx.size = (width, height)
        return out, t_final

    @staticmethod
    def backward(ctx, grad_out, grad_t_final):
        ext = module()
        means2d, conics, opacities, features, tile_offsets, tile_ids, boxes, t_final, n_contrib = ctx.saved_tensors
        width, height = ctx.size
        if not any(ctx.needs_input_grad[:3]):  # fixed geometry: the feature gradient alone, the same bits
            g_features = ext.backward_features(
                means2d, conics, opacities, features, tile_offsets, tile_ids, boxes, t_final, n_contrib,
                grad_out.contiguous(), width, height,
            )
            return None, None, None, g_features, None, None, None, None, None
        g_means2d, g_conics, g_opacities, g_features = ext.backward(
            means2d, conics, opacities, features, tile_offsets, tile_ids, boxes, t_final, n_contrib,
            grad_out.contiguous(), grad_t_final.contiguous(), width, height,
        )
        return g_means2d, g_conics, g_opacities, g_features, None, None, None, None, None


REPLAY_MAX_CHANNELS = 32
"""The most channels `ext.replay_forward` / `replay_backward` take (rasterize.cpp's REPLAY_MAX_BLOCKS
blocks of 8)."""


class _RecordTiles(torch.autograd.Function):
    """A fixed-geometry view's first step: `_RasterizeTiles`' forward and feature-only backward
    (float32), which also record the view's pair weights (`ext.forward_record`, `backward_record`)
    and hand them, once the backward has run, to `store(record)` for `_ReplayTiles`."""

    @staticmethod
    def forward(ctx, features, means2d, conics, opacities, binning, width, height, store):
        ext = module()
        features = features.detach().contiguous()
        out, t_final, n_contrib, f_off, f_pix, f_w = ext.forward_record(means2d, conics, opacities, features,
                                                                         *binning, width, height)
        ctx.args = (means2d, conics, opacities, features, binning, t_final, n_contrib, (f_off, f_pix, f_w),
                    width, height, store)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        means2d, conics, opacities, features, binning, t_final, n_contrib, forward, width, height, store = ctx.args
        g_features, b_off, b_pix, b_w = module().backward_record(means2d, conics, opacities, features, *binning,
                                                                 t_final, n_contrib, grad_out.contiguous(), width,
                                                                 height)
        store(forward + (b_off, b_pix, b_w))
        return g_features, None, None, None, None, None, None, None


class _ReplayTiles(torch.autograd.Function):
    """Features [N, D] composited over one view's recorded pair weights (`_RecordTiles` over
    `binning`: fixed geometry, float32): the bits of `_RasterizeTiles`' output and of its
    feature-only gradient, without recomputing any alpha or transmittance."""

    @staticmethod
    def forward(ctx, features, binning, record, width, height):
        ext = module()
        tile_offsets, tile_ids, _boxes = binning
        out = ext.replay_forward(features.detach().contiguous(), tile_offsets, tile_ids, record[0], record[1],
                                 record[2], width, height)
        ctx.args = (features.shape[0], binning, record, width, height)  # constants of the view, never written
        return out

    @staticmethod
    def backward(ctx, grad_out):
        n, (tile_offsets, tile_ids, _boxes), record, width, height = ctx.args
        g_features = module().replay_backward(grad_out.contiguous(), n, tile_offsets, tile_ids, record[3], record[4],
                                              record[5], width, height)
        return g_features, None, None, None, None


def record_bytes(record) -> int:
    """Memory held by one view's record (the six tensors `_RecordTiles` stores)."""
    return sum(t.numel() * t.element_size() for t in record)


def rasterize_tiles(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    features: Tensor,  # [N, D]
    depths: Tensor,  # [N]
    radii: Tensor,  # [N]
    tile_rect: Tensor,  # [N, 4] int32
    width: int,
    height: int,
) -> tuple[Tensor, Tensor]:
    """-> (features [H, W, D], T_final [H, W]) via the C++ extension, else the torch tiles."""
    if module() is None or means2d.is_cuda:
        return rasterize_torch_tiles(means2d, conics, opacities, features, depths, radii, tile_rect, width, height)
    order = depth_order(radii, depths)
    dtype = torch.promote_types(means2d.dtype, features.dtype)
    return _RasterizeTiles.apply(
        means2d.to(dtype), conics.to(dtype), opacities.to(dtype), features.to(dtype),
        tile_rect.to(torch.int32).contiguous(), order.contiguous(), width, height,
    )


def depth_order(radii: Tensor, depths: Tensor) -> Tensor:
    """Indices [M] int64 of the Gaussians with radii > 0, stably sorted by depth (front to back):
    the C++ radix sort (`econsg_raster::depth_order`) on CPU tensors, else torch's stable argsort;
    the same order either way."""
    ext = module()
    if (ext is not None and not depths.is_cuda and radii.dtype == torch.int32
            and depths.dtype in (torch.float32, torch.float64)):
        return ext.depth_order(radii.contiguous(), depths.detach().contiguous())
    visible = torch.nonzero(radii > 0).squeeze(1)
    return visible[torch.argsort(depths.detach()[visible], stable=True)]


class _CompositeTiles(torch.autograd.Function):
    """`render`'s compositing head in one autograd node: the depth channel rides along with the
    colours, then background, alpha and expected depth. The same arithmetic as the composed torch
    ops of `raster.render` on the other backends, with the backward written out, and both fused
    into the C++ kernels (`econsg_raster::composite_{forward,backward}`: the tile write-out forms
    image, alpha and depth; the tile load forms dL/dout and dL/dT_final from the three output
    grads), so a training step pays for one node and no per-pixel torch ops besides the
    background's two sums."""

    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, background, tile_rect, order, width, height):
        ext = module()
        C = colors.shape[1]
        features = torch.cat([colors.detach(), depths.detach()[:, None]], dim=1)
        means2d, conics, opacities = (t.detach().contiguous() for t in (means2d, conics, opacities))
        bg = None if background is None else background.detach().contiguous()
        image, alpha, depth, t_final, n_contrib, tile_offsets, tile_ids, boxes = ext.composite_forward(
            means2d, conics, opacities, features, tile_rect, order, width, height, bg
        )
        ctx.save_for_backward(means2d, conics, opacities, features, tile_offsets, tile_ids, boxes, t_final, n_contrib,
                              depth, background)
        ctx.size = (width, height, C)
        return image, alpha, depth

    @staticmethod
    def backward(ctx, g_image, g_alpha, g_depth):
        ext = module()
        (means2d, conics, opacities, features, tile_offsets, tile_ids, boxes, t_final, n_contrib,
         depth, background) = ctx.saved_tensors
        width, height, C = ctx.size

        def grad(g):
            return None if g is None else g.to(features.dtype).contiguous()

        g_image, g_alpha, g_depth = grad(g_image), grad(g_alpha), grad(g_depth)
        g_bg = g_t_bg = None
        if g_image is not None and background is not None:
            g_t_bg = (g_image * background).sum(-1)  # d image / d t_final, summed as torch sums it
            if ctx.needs_input_grad[5]:
                g_bg = (g_image * t_final[..., None]).sum((0, 1))
        args = (means2d, conics, opacities, features, tile_offsets, tile_ids, boxes, t_final, n_contrib, depth,
                g_image, g_alpha, g_depth, grad(g_t_bg), width, height)
        if not any(ctx.needs_input_grad[:3]) and not ctx.needs_input_grad[4]:  # fixed geometry: colours alone
            (g_colors,) = ext.composite_backward_features(*args)
            return (None, None, None, g_colors, None, g_bg, None, None, None, None)
        g_means2d, g_conics, g_opacities, g_colors, g_depths = ext.composite_backward(*args)
        return (g_means2d, g_conics, g_opacities, g_colors, g_depths, g_bg, None, None, None, None)


def composite_tiles(
    means2d: Tensor,  # [N, 2]
    conics: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, C]
    depths: Tensor,  # [N]
    radii: Tensor,  # [N]
    tile_rect: Tensor,  # [N, 4] int32
    width: int,
    height: int,
    background: Tensor | None,  # [C]
) -> tuple[Tensor, Tensor, Tensor]:
    """-> (image [H, W, C] over the background, alpha [H, W], expected depth [H, W]) through the C++
    extension (the caller checks `module()`), in one autograd node (`_CompositeTiles`)."""
    order = depth_order(radii, depths)
    dtype = torch.promote_types(means2d.dtype, colors.dtype)
    bg = None if background is None else background.to(dtype)
    return _CompositeTiles.apply(
        means2d.to(dtype), conics.to(dtype), opacities.to(dtype), colors.to(dtype), depths.to(dtype), bg,
        tile_rect.to(torch.int32).contiguous(), order.contiguous(), width, height,
    )
