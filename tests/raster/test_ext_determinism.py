"""The C++ backward sums each Gaussian's per-tile gradients in a fixed order: the same bits
whatever the thread count and however the threads share the tiles (issue 15). Also the work
counters and peak probes the roofline benchmark reads (bench/roofline.py)."""

import pytest
import torch

from raster import _ext, render
from raster_scenes import PARAMS, mixed_scene, with_grad

pytestmark = pytest.mark.skipif(_ext.module() is None, reason="C++ rasteriser extension unavailable")


def _grads(scene, threads):
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        leaves = with_grad(scene)
        res = render(**leaves, backend="cpu")
        (res.image.square().sum() + res.depth.sum() + res.alpha.sum()).backward()
        return [leaves[k].grad.clone() for k in PARAMS]
    finally:
        torch.set_num_threads(old)


def test_backward_is_bit_identical_across_runs_and_thread_counts():
    scene = {k: (v.float() if torch.is_tensor(v) else v) for k, v in mixed_scene(3000, 5, 96, 80, seed=4).items()}
    ref = _grads(scene, 1)
    for threads in (1, 2, 3, 4, 2):
        for a, b in zip(ref, _grads(scene, threads)):
            assert torch.equal(a, b)


@pytest.mark.parametrize("channels", [3, 4, 6, 7, 10])
def test_row_windows_give_the_bits_of_whole_rows(channels):
    """A whole-row float entry runs as one 16-lane vector (the AVX-512 build's default) or as two
    8-lane windows (the default without AVX-512, where GCC lowers 16-float comparisons to scalar
    code): the same images, depths, alphas and gradients bit for bit, on 1 and 2 threads. D = 4, 6
    and 10 (with the depth channel: 3, 5, 9 colours) take the unrolled kernels, the rest the loop."""
    ext = _ext.module()
    scene = {k: (v.float() if torch.is_tensor(v) else v)
             for k, v in mixed_scene(4000, channels, 96, 80, seed=7).items()}

    def run(windows, threads):
        before, old = ext.set_row_windows(windows), torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            leaves = with_grad(scene)
            res = render(**leaves, backend="cpu")
            (res.image.square().sum() + res.depth.sum() + res.alpha.sum()).backward()
            return [res.image.detach(), res.depth.detach(), res.alpha.detach()] + [leaves[k].grad.clone() for k in PARAMS]
        finally:
            torch.set_num_threads(old)
            ext.set_row_windows(before)

    default = ext.row_windows()
    whole = run(False, 1)
    assert whole[0].abs().sum() > 0 and all(torch.isfinite(t).all() for t in whole)
    for threads in (1, 2):
        for a, b in zip(whole, run(True, threads)):
            assert torch.equal(a, b)
    assert ext.row_windows() == default


def test_work_counters_count_rows_lanes_and_calls_then_reset():
    ext = _ext.module()
    scene = {k: (v.float() if torch.is_tensor(v) else v) for k, v in mixed_scene(500, 3, 64, 48, seed=1).items()}
    ext.stats()
    _grads(scene, 1)
    rows_f, rows_b, calls_f, calls_b, lanes_f, lanes_b = ext.stats().tolist()
    assert calls_f == 1 and calls_b == 1
    assert rows_f > 0 and rows_b > 0
    # each row runs on a 16- or an 8-lane window
    assert 8 * rows_f <= lanes_f <= 16 * rows_f and 8 * rows_b <= lanes_b <= 16 * rows_b
    assert lanes_f % 8 == 0 and lanes_b % 8 == 0
    assert ext.stats().tolist() == [0] * 6


def test_peak_probes_measure_positive_rates():
    ext = _ext.module()
    assert ext.fma_probe(200_000, 1) > 0.1  # GFLOP per CPU second
    assert ext.read_probe(1 << 20, 2, 1) > 0.01  # GB/s


@pytest.mark.parametrize("channels", [3, 6, 7, 10])
def test_feature_backward_gives_the_bits_of_the_full_backward(channels):
    """`backward_features` (fixed geometry: the semantic field's FrozenRenderer) returns the feature
    gradient the full backward returns, bit for bit and with the same zero signs: float32 with and
    without row windows, float64, on 1 and 2 threads; the unrolled channel counts (6, 10) and the
    loop (3, 7). The autograd node takes it when no geometry input needs a gradient."""
    ext = _ext.module()
    from raster._ext import _RasterizeTiles, depth_order
    from raster.project import project

    for dtype in (torch.float32, torch.float64):
        scene = {k: (v.to(dtype) if torch.is_tensor(v) else v)
                 for k, v in mixed_scene(4000, channels, 96, 80, seed=11).items()}
        with torch.no_grad():
            p = project(scene["means"], scene["quats"], scene["scales"], scene["viewmat"], scene["K"], 96, 80)
        args = [p.means2d.contiguous(), p.conics.contiguous(), scene["opacities"].contiguous(),
                scene["colors"].contiguous()]
        rect, order = p.tile_rect.to(torch.int32).contiguous(), depth_order(p.radii, p.depths).contiguous()
        out, t_final, n_contrib, offsets, ids, boxes = ext.forward(*args, rect, order, 96, 80)
        g = torch.Generator().manual_seed(channels)
        g_out = torch.randn(out.shape, generator=g, dtype=dtype)
        g_t = torch.randn(t_final.shape, generator=g, dtype=dtype)
        before, old = ext.row_windows(), torch.get_num_threads()
        try:
            for windows in ((True, False) if dtype == torch.float32 else (before,)):
                ext.set_row_windows(windows)
                for threads in (1, 2):
                    torch.set_num_threads(threads)
                    full = ext.backward(*args, offsets, ids, boxes, t_final, n_contrib, g_out, g_t, 96, 80)[3]
                    only = ext.backward_features(*args, offsets, ids, boxes, t_final, n_contrib, g_out, 96, 80)
                    assert full.abs().sum() > 0
                    assert torch.equal(full, only) and torch.equal(full.signbit(), only.signbit())
        finally:
            torch.set_num_threads(old)
            ext.set_row_windows(before)
        # through autograd: features alone need a gradient, so the node takes the feature backward
        feats = args[3].clone().requires_grad_(True)
        res, t_fin = _RasterizeTiles.apply(*args[:3], feats, rect, order, 96, 80)
        (res * g_out).sum().backward()
        assert torch.equal(feats.grad, ext.backward(*args, offsets, ids, boxes, t_final, n_contrib, g_out,
                                                    torch.zeros_like(t_final), 96, 80)[3])


@pytest.mark.parametrize("channels", [3, 5, 6])
def test_colour_backward_of_fixed_geometry_gives_the_bits_of_the_full_backward(channels):
    """`render` with only the colours needing a gradient (the geometry fixed) takes
    `composite_backward_features`: the colour gradient of the full backward, bit for bit, with and
    without a background, on 1 and 2 threads."""
    scene = {k: (v.float() if torch.is_tensor(v) else v) for k, v in mixed_scene(4000, channels, 96, 80, seed=13).items()}
    g = torch.Generator().manual_seed(3)
    w_img, w_a, w_d = (torch.randn(s, generator=g) for s in ((80, 96, channels), (80, 96), (80, 96)))
    old = torch.get_num_threads()
    try:
        for background in (None, torch.linspace(0.1, 0.9, channels)):
            for threads in (1, 2):
                torch.set_num_threads(threads)
                grads = []
                for geometry in (True, False):
                    leaves = with_grad(scene) if geometry else dict(scene)
                    colors = scene["colors"].clone().requires_grad_(True)
                    leaves["colors"] = colors
                    res = render(**leaves, background=background, backend="cpu")
                    ((res.image * w_img).sum() + (res.alpha * w_a).sum() + (res.depth * w_d).sum()).backward()
                    grads.append(colors.grad)
                assert grads[0].abs().sum() > 0
                assert torch.equal(grads[0], grads[1]) and torch.equal(grads[0].signbit(), grads[1].signbit())
    finally:
        torch.set_num_threads(old)


def test_feature_backward_refuses_inputs_of_another_size():
    ext = _ext.module()
    from raster._ext import depth_order
    from raster.project import project

    scene = {k: (v.float() if torch.is_tensor(v) else v) for k, v in mixed_scene(500, 3, 48, 32, seed=2).items()}
    with torch.no_grad():
        p = project(scene["means"], scene["quats"], scene["scales"], scene["viewmat"], scene["K"], 48, 32)
    args = [p.means2d.contiguous(), p.conics.contiguous(), scene["opacities"].contiguous(), scene["colors"].contiguous()]
    out, t_final, n_contrib, offsets, ids, boxes = ext.forward(
        *args, p.tile_rect.to(torch.int32).contiguous(), depth_order(p.radii, p.depths).contiguous(), 48, 32)
    with pytest.raises(RuntimeError, match="backward_features' inputs do not fit"):
        ext.backward_features(*args, offsets, ids, boxes, t_final, n_contrib, torch.ones_like(out), 64, 32)
