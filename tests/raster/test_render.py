"""The C++ tile rasteriser (and the torch tile fallback) against the dense reference."""

from __future__ import annotations

import pytest
import torch

from raster import render
from raster_scenes import PARAMS, mixed_scene, with_grad


def _render_and_grads(scene: dict, backend: str, background=None, seed: int = 1):
    leaves = with_grad(scene)
    res = render(**leaves, background=background, backend=backend)
    g = torch.Generator().manual_seed(seed)
    w_img = torch.randn(res.image.shape, generator=g, dtype=res.image.dtype)
    w_alpha = torch.randn(res.alpha.shape, generator=g, dtype=res.image.dtype)
    w_depth = torch.randn(res.depth.shape, generator=g, dtype=res.image.dtype)
    loss = (res.image * w_img).sum() + (res.alpha * w_alpha).sum() + 0.1 * (res.depth * w_depth).sum()
    loss.backward()
    return res, {k: leaves[k].grad for k in PARAMS}


@pytest.mark.parametrize("n", [3, 40, 250])
@pytest.mark.parametrize("channels", [1, 3, 9])
@pytest.mark.parametrize("with_background", [False, True])
def test_cpu_matches_reference_values_and_gradients(n, channels, with_background):
    scene = mixed_scene(n, channels, width=37, height=29, seed=n + channels)
    bg = torch.linspace(0.2, 0.9, channels, dtype=torch.float64) if with_background else None
    ref, ref_grads = _render_and_grads(scene, "reference", bg)
    cpu, cpu_grads = _render_and_grads(scene, "cpu", bg)
    assert ref.alpha.max() > (0.5 if n > 3 else 0.0)  # the scene is actually drawn
    for name in ("image", "alpha", "depth"):
        torch.testing.assert_close(getattr(cpu, name), getattr(ref, name), rtol=1e-10, atol=1e-10)
    assert torch.equal(cpu.radii, ref.radii)
    for k in PARAMS:
        torch.testing.assert_close(cpu_grads[k], ref_grads[k], rtol=1e-8, atol=1e-10, msg=f"grad of {k}")
    torch.testing.assert_close(cpu.means2d.grad, ref.means2d.grad, rtol=1e-8, atol=1e-10)


def test_cpu_matches_reference_float32():
    scene = {k: (v.float() if torch.is_tensor(v) else v) for k, v in mixed_scene(300, 9, 50, 37, seed=3).items()}
    ref, ref_grads = _render_and_grads(scene, "reference")
    cpu, cpu_grads = _render_and_grads(scene, "cpu")
    assert cpu.image.dtype == torch.float32
    torch.testing.assert_close(cpu.image, ref.image, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cpu.alpha, ref.alpha, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cpu.depth, ref.depth, rtol=1e-4, atol=1e-4)
    for k in PARAMS:
        scale = ref_grads[k].abs().max()
        assert (cpu_grads[k] - ref_grads[k]).abs().max() <= 1e-4 * scale, k


def test_torch_tiles_match_reference():
    scene = mixed_scene(120, 3, 40, 35, seed=7)
    ref, ref_grads = _render_and_grads(scene, "reference")
    tiles, tile_grads = _render_and_grads(scene, "torch")
    torch.testing.assert_close(tiles.image, ref.image, rtol=1e-10, atol=1e-10)
    for k in PARAMS:
        torch.testing.assert_close(tile_grads[k], ref_grads[k], rtol=1e-8, atol=1e-10)


def test_image_bigger_than_one_tile_row_and_odd_sizes():
    # 70 x 33 pixels: partial tiles on both edges
    scene = mixed_scene(200, 2, 70, 33, seed=11)
    ref, _ = _render_and_grads(scene, "reference")
    cpu, _ = _render_and_grads(scene, "cpu")
    assert cpu.image.shape == (33, 70, 2)
    torch.testing.assert_close(cpu.image, ref.image, rtol=1e-10, atol=1e-10)


def test_culled_gaussians_get_zero_finite_gradients():
    scene = mixed_scene(30, 3, 32, 24, seed=5)
    cpu, grads = _render_and_grads(scene, "cpu")
    behind = torch.arange(3)  # mixed_scene puts n // 10 Gaussians behind the camera first
    assert (cpu.radii[behind] == 0).all()
    for k in PARAMS:
        assert torch.isfinite(grads[k]).all(), k
        assert (grads[k][behind] == 0).all(), k


def test_fallback_warns_once_and_still_renders(monkeypatch):
    from raster import _ext

    scene = mixed_scene(20, 3, 20, 18, seed=2)
    expected = render(**scene, backend="reference").image

    def broken_build(verbose=False):
        raise RuntimeError("no compiler here")

    _ext.module.cache_clear()
    monkeypatch.setattr(_ext, "build", broken_build)
    try:
        with pytest.warns(UserWarning, match="PyTorch tile rasteriser"):
            image = render(**scene, backend="cpu").image
        torch.testing.assert_close(image, expected, rtol=1e-10, atol=1e-10)
    finally:
        _ext.module.cache_clear()
        monkeypatch.undo()


@pytest.mark.parametrize(
    "change, message",
    [(("quats", torch.zeros(5, 3)), "quats"), (("colors", torch.zeros(5, 0)), "channel"), (("K", torch.eye(4)), "K")],
)
def test_bad_input_names_the_argument(change, message):
    scene = mixed_scene(5, 3, 16, 16)
    scene[change[0]] = change[1].double()
    with pytest.raises(ValueError, match=message):
        render(**scene)


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend"):
        render(**mixed_scene(5, 3, 16, 16), backend="vulkan")


def test_thread_count_does_not_change_the_result():
    scene = {k: (v.float() if torch.is_tensor(v) else v) for k, v in mixed_scene(400, 3, 64, 48, seed=8).items()}
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one, one_grads = _render_and_grads(scene, "cpu")
        torch.set_num_threads(2)
        two, two_grads = _render_and_grads(scene, "cpu")
    finally:
        torch.set_num_threads(old)
    assert torch.equal(one.image, two.image)  # tiles are independent in forward
    for k in PARAMS:  # per-thread partial sums: only the float32 summation order differs
        assert (two_grads[k] - one_grads[k]).abs().max() <= 1e-5 * one_grads[k].abs().max(), k


@pytest.mark.parametrize("backend", ["cpu", "reference", "torch"])
def test_empty_and_fully_culled_scenes_render_background(backend):
    bg = torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64)
    empty = mixed_scene(4, 3, 20, 17)
    for k in PARAMS:
        empty[k] = empty[k][:0]
    behind = mixed_scene(4, 3, 20, 17)
    behind["means"] = behind["means"] @ torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)) - 50
    for scene in (empty, behind):
        res = render(**with_grad(scene), background=bg, backend=backend)
        torch.testing.assert_close(res.image, bg.expand(17, 20, 3))
        assert res.alpha.abs().max() == 0 and res.depth.abs().max() == 0
        assert (res.radii == 0).all()
