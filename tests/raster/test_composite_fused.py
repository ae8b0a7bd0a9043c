"""`render`'s compositing head runs inside the C++ kernels (`econsg_raster::composite_forward` /
`composite_backward`): it must give the same bits as the torch head it replaced (the raw kernels
plus torch ops for background, alpha, depth and the assembled dL/dout, dL/dT_final). Also the
binning, which runs on several threads: the same lists whatever the thread count."""

import pytest
import torch

from raster import _ext
from raster.project import project
from raster_scenes import mixed_scene

pytestmark = pytest.mark.skipif(_ext.module() is None, reason="C++ rasteriser extension unavailable")


def _projected(n, C, W, H, seed, dtype):
    sc = mixed_scene(n, C, W, H, seed=seed, dtype=dtype)
    with torch.no_grad():
        p = project(sc["means"], sc["quats"], sc["scales"], sc["viewmat"], sc["K"], W, H)
    order = _ext.depth_order(p.radii, p.depths).contiguous()
    return (p.means2d.contiguous(), p.conics.contiguous(), sc["opacities"].contiguous(), sc["colors"].contiguous(),
            p.depths.contiguous(), p.tile_rect.to(torch.int32).contiguous(), order)


def _torch_head(m2d, conics, opac, colors, depths, rect, order, W, H, bg, g_image, g_alpha, g_depth):
    """The head as torch ops around the raw kernels (session 5's `_CompositeTiles`)."""
    ext = _ext.module()
    C = colors.shape[1]
    feats = torch.cat([colors, depths[:, None]], 1)
    out, t_final, n_contrib, offsets, ids, boxes = ext.forward(m2d, conics, opac, feats, rect, order, W, H)
    alpha = 1 - t_final
    image = out[..., :C]
    if bg is not None:
        image = image + t_final[..., None] * bg
    alpha_safe = alpha.clamp(min=1e-10)
    depth = out[..., C] / alpha_safe
    g_out = feats.new_zeros(H, W, C + 1)
    g_t = t_final.new_zeros(H, W)
    g_out[..., :C] = g_image
    if bg is not None:
        g_t += (g_image * bg).sum(-1)
    g_t -= g_alpha
    g_num = g_depth / alpha_safe
    g_out[..., C] = g_num
    g_t += torch.where(1 - t_final >= 1e-10, g_num * depth, 0.0)
    g = ext.backward(m2d, conics, opac, feats, offsets, ids, boxes, t_final, n_contrib, g_out, g_t, W, H)
    return [image, alpha, depth], [g[0], g[1], g[2], g[3][:, :C], g[3][:, C]]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("with_background", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_fused_head_is_bit_identical_to_the_torch_head(dtype, with_background, seed):
    W, H, C = 53, 37, 3  # partial tiles on both axes
    m2d, conics, opac, colors, depths, rect, order = _projected(400, C, W, H, seed, dtype)
    g = torch.Generator().manual_seed(seed)
    bg = torch.rand(C, generator=g, dtype=dtype) if with_background else None
    g_image = torch.randn(H, W, C, generator=g, dtype=dtype)
    g_alpha = torch.randn(H, W, generator=g, dtype=dtype)
    g_depth = torch.randn(H, W, generator=g, dtype=dtype)
    want_out, want_grads = _torch_head(m2d, conics, opac, colors, depths, rect, order, W, H, bg, g_image, g_alpha,
                                       g_depth)

    ext = _ext.module()
    feats = torch.cat([colors, depths[:, None]], 1)
    image, alpha, depth, t_final, n_contrib, offsets, ids, boxes = ext.composite_forward(
        m2d, conics, opac, feats, rect, order, W, H, bg)
    g_t_bg = None if bg is None else (g_image * bg).sum(-1)
    grads = ext.composite_backward(m2d, conics, opac, feats, offsets, ids, boxes, t_final, n_contrib, depth,
                                   g_image, g_alpha, g_depth, g_t_bg, W, H)
    for a, b in zip(want_out + want_grads, [image, alpha, depth] + list(grads)):
        assert a.shape == b.shape and torch.equal(a, b)
    assert alpha.max() > 0.5 and depth.max() > 0  # the scene does cover pixels


def test_absent_output_grads_count_as_zero():
    W, H, C = 40, 30, 3
    args = _projected(300, C, W, H, 2, torch.float64)
    m2d, conics, opac, colors, depths, rect, order = args
    ext = _ext.module()
    feats = torch.cat([colors, depths[:, None]], 1)
    fw = ext.composite_forward(m2d, conics, opac, feats, rect, order, W, H, None)
    image, alpha, depth, t_final, n_contrib, offsets, ids, boxes = fw
    g_image = torch.randn(H, W, C, dtype=torch.float64)
    zeros = torch.zeros(H, W, dtype=torch.float64)
    common = (m2d, conics, opac, feats, offsets, ids, boxes, t_final, n_contrib, depth)
    only_image = ext.composite_backward(*common, g_image, None, None, None, W, H)
    with_zeros = ext.composite_backward(*common, g_image, zeros, zeros, None, W, H)
    for a, b in zip(only_image, with_zeros):
        assert torch.equal(a, b)
    assert only_image[3].abs().sum() > 0 and torch.equal(only_image[4], torch.zeros_like(only_image[4]))
    with pytest.raises(RuntimeError, match="g_alpha"):
        ext.composite_backward(*common, g_image, zeros.float(), None, None, W, H)


def test_binning_is_the_same_on_any_thread_count():
    # 20k Gaussians: the binning splits the depth order into up to 4 parts
    m2d, conics, opac, _, _, rect, order = _projected(20000, 3, 160, 120, 3, torch.float32)
    ext = _ext.module()
    old = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2, 3, 4):
            torch.set_num_threads(threads)
            results.append(ext.bin(m2d, conics, opac, rect, order, 160, 120))
    finally:
        torch.set_num_threads(old)
    for other in results[1:]:
        for a, b in zip(results[0], other):
            assert torch.equal(a, b)
    offsets, ids, _ = results[0]
    # every tile's list in depth order (rank of the id in `order`)
    rank = torch.empty(m2d.shape[0], dtype=torch.long)
    rank[order] = torch.arange(order.numel())
    for t in range(offsets.numel() - 1):
        r = rank[ids[offsets[t]:offsets[t + 1]].long()]
        assert bool((r[1:] > r[:-1]).all())


def test_lists_hold_every_tile_a_gaussian_draws_in_and_not_every_tile_of_its_rect():
    """A Gaussian's list entries are the tiles of its radius's rect where it may draw: every tile
    with a pixel of alpha >= 1/255 (checked pixel by pixel), but not the tiles its reach box misses
    (a faint Gaussian's box is far smaller than its 3-sigma rect) nor those its elongated ellipse
    passes by; and the renders and gradients stay the kernels' (the other tests here)."""
    W, H = 64, 48
    m2d, conics, opac, _, _, rect, order = _projected(600, 3, W, H, 4, torch.float64)
    opac = opac.clone()
    opac[order[:60]] = 0.005  # log(255 o) ~ 0.24: a reach box ~0.7 sigma wide against the rect's 3 sigma
    ext = _ext.module()
    offsets, ids, boxes = ext.bin(m2d, conics, opac, rect, order, W, H)
    n_tx = (W + 15) // 16
    entries = set()
    for t in range(offsets.numel() - 1):
        entries.update((int(g), t) for g in ids[offsets[t]:offsets[t + 1]])
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    tile = (ys.long() // 16) * n_tx + xs.long() // 16
    needed, in_rects = set(), 0
    for g in order.tolist():
        r = rect[g].tolist()
        in_rects += max(0, r[1] - r[0] + 1) * max(0, r[3] - r[2] + 1)
        dx, dy = m2d[g, 0] - xs, m2d[g, 1] - ys
        a, b, c = conics[g].tolist()
        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
        draws = (power <= 0) & (opac[g] * torch.exp(power) >= 1.0 / 255.0)
        needed.update((g, int(t)) for t in torch.unique(tile[draws]))
    assert needed <= entries  # no tile a Gaussian draws in is missing
    assert len(entries) < 0.85 * in_rects  # and far from every tile of the rects
    assert len(needed) > 100
