"""FrozenRenderer's replay of recorded blending weights (`econsg_raster::record`, `replay_forward`,
`replay_backward`) against the tile kernels it replaces: the same bits, forward and gradient."""

import math

import pytest
import torch

from pipeline.stage import StageError
from raster import _ext
from semantic.rendering import Camera, FrozenRenderer, Geometry

pytestmark = pytest.mark.skipif(_ext.module() is None, reason="C++ extension unavailable")


def _scene(n: int, W: int, H: int, seed: int, opacity_shift: float = 0.0):
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([(2 * torch.rand(n, generator=g) - 1) * 1.5, (2 * torch.rand(n, generator=g) - 1) * 1.2,
                         3 + 2 * torch.rand(n, generator=g)], -1)
    # a spread of sizes: narrow Gaussians take 8-lane windows, wide ones whole rows
    geom = Geometry.from_raw(means, math.log(0.04) + 0.8 * torch.randn(n, 3, generator=g),
                             torch.randn(n, 4, generator=g), torch.randn(n, generator=g) + opacity_shift)
    fx = 0.5 * W / math.tan(math.radians(30))
    K = torch.tensor([[fx, 0.0, (W - 1) / 2], [0.0, fx, (H - 1) / 2], [0.0, 0.0, 1.0]])
    cams = []
    for i in range(2):
        vm = torch.eye(4)
        vm[0, 3], vm[1, 3] = 0.1 * math.cos(i), 0.1 * math.sin(i)
        cams.append(Camera(vm, K, W, H))
    return geom, cams


def _run(frozen: FrozenRenderer, cams, values, g_outs):
    out = []
    for _ in range(2):  # the second round replays what the first recorded
        for cam, g_out in zip(cams, g_outs):
            v = values.clone().requires_grad_(True)
            y = frozen(v, cam)
            y.backward(g_out)
            out.append((y.detach(), v.grad))
    return out


def _same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    return torch.equal(a, b) and torch.equal(torch.signbit(a), torch.signbit(b))


@pytest.mark.parametrize("channels", [1, 3, 6, 16, 20])
def test_replay_gives_the_kernels_bits(channels):
    # opacities shifted up: many pixels stop early (T below 1e-4), so the record's cut-offs count too
    geom, cams = _scene(2500, 67, 45, seed=channels, opacity_shift=1.5)
    g = torch.Generator().manual_seed(100 + channels)
    values = torch.randn(geom.means.shape[0], channels, generator=g)
    g_outs = [torch.randn(45, 67, channels, generator=g) for _ in cams]
    threads = torch.get_num_threads()
    windows = _ext.module().row_windows()
    try:
        runs = {}
        for split in (True, False):  # the 8-lane windows of whole rows, and the 16-lane rows
            _ext.module().set_row_windows(split)
            for nt in (1, 2, 3):
                torch.set_num_threads(nt)
                for replay in (False, True):
                    frozen = FrozenRenderer(geom, replay=replay)
                    runs[(split, nt, replay)] = _run(frozen, cams, values, g_outs)
                    assert (frozen.recorded_bytes > 0) == replay
    finally:
        torch.set_num_threads(threads)
        _ext.module().set_row_windows(windows)
    base = runs[(True, 1, False)]
    assert base[0][0].abs().sum() > 0 and base[0][1].abs().sum() > 0
    for key, run in runs.items():
        for (y0, g0), (y1, g1) in zip(base, run):
            assert _same_bits(y0, y1), key
            assert _same_bits(g0, g1), key


def test_the_budget_bounds_the_records_and_a_camera_past_it_gets_the_kernels():
    geom, cams = _scene(1500, 48, 40, seed=7)
    g = torch.Generator().manual_seed(8)
    values = torch.randn(geom.means.shape[0], 6, generator=g)
    g_outs = [torch.randn(40, 48, 6, generator=g) for _ in cams]
    full = FrozenRenderer(geom)
    want = _run(full, cams, values, g_outs)
    per_view = full.recorded_bytes // 2
    assert len(full._records) == 2 and per_view > 0
    for budget, recorded in ((0, 0), (per_view + per_view // 2, 1)):
        frozen = FrozenRenderer(geom, replay_budget=budget)
        got = _run(frozen, cams, values, g_outs)
        assert len(frozen._records) == recorded
        assert sum(_ext.record_bytes(r) for _, r in frozen._records.values()) <= budget
        for (y0, g0), (y1, g1) in zip(want, got):
            assert _same_bits(y0, y1) and _same_bits(g0, g1)


def _first_step(frozen: FrozenRenderer, cam, channels: int) -> None:
    """One step through `frozen` (forward and backward): what records the view."""
    v = torch.zeros(frozen.geom.means.shape[0], channels, requires_grad=True)
    frozen(v, cam).sum().backward()


def test_the_records_hold_each_drawn_pair_once_with_its_weight():
    geom, cams = _scene(1200, 48, 40, seed=3)
    frozen = FrozenRenderer(geom)
    _first_step(frozen, cams[0], 2)
    _, means2d, conics, opac, rect, order, binning = frozen._cache[id(cams[0])]
    f_off, f_pix, f_w, b_off, b_pix, b_w = frozen._records[id(cams[0])][1]
    n_entries = binning[1].numel()
    assert f_off.numel() == b_off.numel() == n_entries + 1
    # the two walks draw the same pairs (weights alpha T as each computes T), and every weight is positive
    assert torch.equal(torch.diff(f_off), torch.diff(b_off))
    assert int(f_w.numel()) > 0 and bool((f_w > 0).all()) and bool((b_w > 0).all())
    # per pixel the weights add up to the pixel's alpha, 1 - T_final, as a constant channel of 1 renders it
    ones = frozen(torch.ones(geom.means.shape[0], 1), cams[0])[..., 0]
    _, t_final, _ = _ext.module().forward_binned(means2d, conics, opac, torch.ones(geom.means.shape[0], 1),
                                                 *binning, 48, 40)
    torch.testing.assert_close(ones, 1 - t_final, rtol=0, atol=1e-5)


def test_replay_takes_at_most_its_channel_blocks():
    geom, cams = _scene(800, 32, 24, seed=5)
    frozen = FrozenRenderer(geom)
    wide = torch.randn(geom.means.shape[0], _ext.REPLAY_MAX_CHANNELS + 1)
    kernel = FrozenRenderer(geom, replay=False)(wide, cams[0])
    assert _same_bits(frozen(wide, cams[0]), kernel)  # past the blocks: the kernels, nothing recorded
    assert frozen.recorded_bytes == 0
    _first_step(frozen, cams[0], 4)
    _, _, _, _, _, _, binning = frozen._cache[id(cams[0])]
    record = frozen._records[id(cams[0])][1]
    with pytest.raises(RuntimeError, match="1 to 32 channels"):
        _ext.module().replay_forward(wide, binning[0], binning[1], record[0], record[1], record[2], 32, 24)


def test_the_budget_comes_from_the_environment(monkeypatch):
    from semantic import rendering

    geom, cams = _scene(600, 32, 24, seed=9)
    monkeypatch.setenv(rendering.REPLAY_ENV, "0")
    frozen = FrozenRenderer(geom)
    frozen(torch.randn(600, 6), cams[0])
    assert frozen.replay_budget == 0 and not frozen._records
    monkeypatch.setenv(rendering.REPLAY_ENV, "1.5")
    assert FrozenRenderer(geom).replay_budget == int(1.5 * 2**20)
    monkeypatch.delenv(rendering.REPLAY_ENV)
    assert FrozenRenderer(geom).replay_budget == rendering.REPLAY_BUDGET
    for bad in ("-1", "lots", "inf", "nan"):
        monkeypatch.setenv(rendering.REPLAY_ENV, bad)
        with pytest.raises(StageError, match="ECONSG_FIELD_REPLAY_MB"):
            FrozenRenderer(geom)


def test_a_view_is_recorded_by_a_step_with_a_backward_and_kept_once():
    geom, cams = _scene(900, 40, 32, seed=11)
    frozen = FrozenRenderer(geom)
    with torch.no_grad():  # no backward to come: the kernels, nothing recorded
        frozen(torch.randn(900, 6), cams[0])
    assert not frozen._records and frozen.recorded_bytes == 0
    v = torch.randn(900, 6, requires_grad=True)
    out = frozen(v, cams[0])
    assert not frozen._records  # kept only once the backward has run
    out.sum().backward()
    assert len(frozen._records) == 1
    # rendered twice before one backward: two records made, one kept
    w = torch.randn(900, 6, requires_grad=True)
    (frozen(w, cams[1]).sum() + frozen(w, cams[1]).sum()).backward()
    assert len(frozen._records) == 2
    assert frozen.recorded_bytes == sum(_ext.record_bytes(r) for _, r in frozen._records.values())
