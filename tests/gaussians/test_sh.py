import math

import numpy as np
import pytest
import torch

from gaussians.sh import C0, eval_sh, num_sh_coeffs, rgb_to_sh, sh_basis, sh_colors, sh_to_rgb


def fibonacci_sphere(n: int) -> torch.Tensor:
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (3 - math.sqrt(5)) * i
    r = torch.sqrt(1 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


def test_degree0_colour_is_the_dc_formula():
    dc = torch.tensor([[[0.3, -2.0, 2.0]]])  # [1, 1, 3]
    dirs = torch.tensor([[0.2, -0.5, 0.8]])
    got = sh_colors(0, dc, dirs, torch.zeros(3))
    want = torch.clamp_min(C0 * dc[:, 0] + 0.5, 0.0)
    assert torch.allclose(got, want)
    assert got[0, 0].item() == pytest.approx(0.28209479177387814 * 0.3 + 0.5)
    assert got[0, 1].item() == 0.0  # clamped below at 0, as the 3DGS rasteriser does


def test_rgb_to_sh_inverts_sh_to_rgb():
    rgb = torch.rand(10, 3)
    assert torch.allclose(sh_to_rgb(rgb_to_sh(rgb)), rgb, atol=1e-6)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_basis_is_orthonormal_on_the_sphere(degree):
    n = 40_000
    dirs = fibonacci_sphere(n)
    Y = sh_basis(degree, dirs)  # [n, K]
    gram = (4 * math.pi / n) * Y.T @ Y
    assert torch.allclose(gram, torch.eye(num_sh_coeffs(degree), dtype=torch.float64), atol=2e-3)


def test_3dgs_sign_convention_of_band_1():
    # 3DGS: -C1 y sh1 + C1 z sh2 - C1 x sh3
    Y = sh_basis(1, torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    C1 = 0.4886025119029199
    assert torch.allclose(Y[:, 1:], torch.tensor([[0, 0, -C1], [-C1, 0, 0], [0, C1, 0]]))


def test_lower_degree_ignores_higher_bands():
    sh = torch.randn(5, 16, 3)
    dirs = torch.randn(5, 3)
    sh2 = sh.clone()
    sh2[:, 4:] = 7.0
    assert torch.allclose(eval_sh(1, sh, dirs), eval_sh(1, sh2, dirs))
    assert not torch.allclose(eval_sh(3, sh, dirs), eval_sh(3, sh2, dirs))


def test_eval_sh_normalises_directions_and_checks_sizes():
    sh = torch.randn(4, 16, 3)
    d = torch.randn(4, 3)
    assert torch.allclose(eval_sh(3, sh, d), eval_sh(3, sh, 5.0 * d), atol=1e-5)
    with pytest.raises(ValueError, match="needs 16"):
        eval_sh(3, sh[:, :9], d)
    with pytest.raises(ValueError):
        num_sh_coeffs(4)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_split_evaluation_equals_the_concatenated_one(degree):
    from gaussians.sh import eval_sh_split

    g = torch.Generator().manual_seed(degree)
    sh = torch.randn(7, 16, 3, generator=g, dtype=torch.float64)
    dirs = torch.randn(7, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(eval_sh_split(degree, sh[:, :1], sh[:, 1:], dirs), eval_sh(degree, sh, dirs))


def _sh_inputs(n, channels, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype)
    campos = torch.randn(3, generator=g, dtype=dtype)
    dc = torch.randn(n, 1, channels, generator=g, dtype=dtype)  # large enough that some clamp at 0
    rest = 0.5 * torch.randn(n, 15, channels, generator=g, dtype=dtype)
    return means, campos, dc, rest


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
@pytest.mark.parametrize("channels", [1, 3, 7])
def test_cpp_sh_colours_match_autograd(degree, channels):
    from gaussians import sh as sh_mod
    from raster import _ext

    if _ext.module() is None:
        pytest.skip("the C++ extension did not build")
    means, campos, dc, rest = _sh_inputs(50, channels, seed=degree + 10 * channels)
    results = []
    for use_ext in (True, False):
        leaves = [t.clone().requires_grad_(True) for t in (means, dc, rest)]
        if use_ext:
            out = sh_mod.sh_colors_split(degree, leaves[1], leaves[2], leaves[0], campos)
        else:
            out = torch.clamp_min(sh_mod.eval_sh_split(degree, leaves[1], leaves[2], leaves[0] - campos) + 0.5, 0.0)
        weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=out.dtype)
        (out * weights).sum().backward()
        # at degree 0 autograd leaves the unused inputs without a gradient: the C++ path gives zeros
        results.append((out.detach(), *[torch.zeros_like(t) if t.grad is None else t.grad for t in leaves]))
    assert 0 < int((results[1][0] == 0).sum()) < results[1][0].numel()  # the clamp is exercised
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    # the model's colours (the C++ path) equal sh_colors of the concatenated coefficients
    torch.testing.assert_close(results[0][0], sh_colors(degree, torch.cat([dc, rest], 1), means, campos))


def test_cpp_sh_gradcheck():
    from gaussians.sh import sh_colors_split
    from raster import _ext

    if _ext.module() is None:
        pytest.skip("the C++ extension did not build")
    means, campos, dc, rest = _sh_inputs(6, 3, seed=3)
    dc = dc.abs() + 1.0  # away from the clamp's kink
    args = tuple(t.clone().requires_grad_(True) for t in (dc, rest, means))
    assert torch.autograd.gradcheck(lambda a, b, c: sh_colors_split(3, a, b, c, campos), args, eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("channels", [3, 5])
def test_cpp_sh_batches_equal_one_gaussian_at_a_time(dtype, channels):
    """The kernel runs Gaussians in batches of 16 (float) or 8 (double) lanes, padding the last
    one; each lane must be exactly the one-Gaussian result, for every degree."""
    from raster import _ext

    if _ext.module() is None:
        pytest.skip("the C++ extension did not build")
    means, campos, dc, rest = (t.to(dtype) for t in _sh_inputs(21, channels, seed=7))
    means[3] = campos  # a direction of zero length (normalised with F.normalize's eps)
    g_out = torch.randn(21, channels, generator=torch.Generator().manual_seed(2)).to(dtype)
    ops = torch.ops.econsg_sh
    for degree in range(4):
        out = ops.forward(degree, means, campos, dc, rest)
        grads = ops.backward(degree, means, campos, dc, rest, g_out)
        # the clamp read off the forward's colours is the recomputed one
        for a, b in zip(grads, ops.backward(degree, means, campos, dc, rest, g_out, out)):
            assert torch.equal(a, b)
        for i in range(21):
            one = slice(i, i + 1)
            assert torch.equal(out[one], ops.forward(degree, means[one], campos, dc[one], rest[one]))
            for a, b in zip(grads, ops.backward(degree, means[one], campos, dc[one], rest[one], g_out[one])):
                assert torch.equal(a[one], b)
    # two threads (each takes at least 2^16 Gaussians): the chunk edge falls inside a batch
    big = [t.repeat(6300, *([1] * (t.dim() - 1))) for t in (means, dc, rest, g_out)]
    n_threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        got = [ops.forward(3, big[0], campos, big[1], big[2]), *ops.backward(3, big[0], campos, *big[1:])]
        got += ops.backward(3, big[0], campos, *big[1:], got[0])
    finally:
        torch.set_num_threads(n_threads)
    want = [ops.forward(3, means, campos, dc, rest), *ops.backward(3, means, campos, dc, rest, g_out)]
    want += want[1:]
    for a, b in zip(got, want):
        assert torch.equal(a, b.repeat(6300, *([1] * (b.dim() - 1))))
