import numpy as np
import pytest
import torch

from gaussians.model import GaussianModel, knn_initial_scales
from gaussians.sh import sh_colors


def test_knn_scale_is_the_rms_distance_of_three_neighbours():
    g = np.stack(np.meshgrid(*[np.arange(5) * 0.1] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    s = knn_initial_scales(g)
    interior = np.all((g > 0.05) & (g < 0.35), axis=1)
    np.testing.assert_allclose(s[interior], 0.1, rtol=1e-6)
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3], [10, 10, 10]], float)
    # the origin's neighbours are at 1, 2, 3: sqrt((1 + 4 + 9) / 3)
    assert knn_initial_scales(pts)[0] == pytest.approx(np.sqrt(14 / 3))


def test_from_points_reproduces_point_colours_and_is_isotropic():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(20, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (20, 3)).astype(np.uint8)
    m = GaussianModel.from_points(pts, cols, max_sh_degree=3, init_opacity=0.1)
    assert m.sh().shape == (20, 16, 3) and m.num_gaussians == 20
    c = sh_colors(3, m.sh(), m.means, torch.tensor([5.0, 0.0, 0.0]))  # higher bands are zero
    np.testing.assert_allclose(c.detach().numpy(), cols / 255.0, atol=1e-6)
    assert torch.allclose(m.opacities(), torch.full((20,), 0.1))
    s = m.scales()
    assert torch.allclose(s[:, 0], s[:, 1]) and torch.allclose(s[:, 0], s[:, 2])
    assert torch.allclose(m.unit_quats(), torch.tensor([1.0, 0, 0, 0]).expand(20, 4))


def test_arrays_round_trip_and_nonfinite_detection():
    m = GaussianModel.from_points(np.random.default_rng(2).normal(size=(8, 3)), np.full((8, 3), 0.5), 2)
    a = m.to_arrays()
    assert {k: v.shape for k, v in a.items()} == {"means": (8, 3), "log_scales": (8, 3), "quats": (8, 4),
                                                  "opacity_logits": (8,), "sh": (8, 9, 3)}
    back = GaussianModel.from_arrays(a)
    assert back.max_sh_degree == 2 and back.active_sh_degree == 2
    for k, v in back.to_arrays().items():
        np.testing.assert_array_equal(v, a[k])
    assert m.first_nonfinite() is None
    with torch.no_grad():
        m.log_scales[3, 1] = float("inf")
    assert m.first_nonfinite() == "log_scales"


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError, match="quats"):
        GaussianModel(torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3),
                      torch.zeros(3, 1, 3), torch.zeros(3, 15, 3))


def test_activations_do_not_depend_on_the_thread_count():
    """torch's sigmoid gives another last bit to the elements its per-thread scalar tail computes,
    so plain torch.sigmoid of this vector differs between one and two threads; the model's
    activations give the two-thread values on any thread count, gradients included."""
    import torch

    from gaussians.model import activate_opacities, activate_scales

    x = torch.randn(39998, generator=torch.Generator().manual_seed(1)) * 2
    z = torch.randn(39998, 3, generator=torch.Generator().manual_seed(3))
    gx = torch.randn(39998, generator=torch.Generator().manual_seed(2))
    before = torch.get_num_threads()
    try:
        plain, ours = {}, {}
        for nt in (1, 2, 3):
            torch.set_num_threads(nt)
            plain[nt] = torch.sigmoid(x)
            xl, zl = x.clone().requires_grad_(), z.clone().requires_grad_()
            o, s = activate_opacities(xl), activate_scales(zl)
            (o * gx).sum().backward()
            s.sum().backward()
            ours[nt] = (o.detach(), xl.grad, s.detach(), zl.grad)
    finally:
        torch.set_num_threads(before)
    # The failure this guards against: plain[1] != plain[2] on the AVX-512 hosts of sessions 7-8
    # (torch's scalar tail rounds otherwise than its AVX-512 sigmoid); on session 9's AVX2 host the
    # two agree, so that is not asserted here: what is, holds on both.
    assert torch.equal(ours[2][0], plain[2])
    for nt in (1, 3):
        assert all(torch.equal(a, b) for a, b in zip(ours[nt], ours[2]))


def test_split_as_reference_equals_the_piecewise_graph():
    """The one-node split (pieces written into one tensor, one elementwise backward) gives the
    values and gradients of the plain piece-by-piece autograd graph, for every fn it covers."""
    from gaussians.model import reference_pieces, split_as_reference

    g = torch.Generator().manual_seed(5)
    for fn, x in ((torch.exp, torch.randn(40001, 3, generator=g) * 3),
                  (torch.sigmoid, torch.randn(70001, generator=g) * 8),
                  (torch.log, torch.rand(50000, generator=g) * 5 + 1e-6)):
        grad = torch.randn(x.shape, generator=g)
        a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
        ya = split_as_reference(fn, a)
        yb = torch.cat([fn(b.reshape(-1)[s:e]) for s, e in reference_pieces(b.numel())]).view(b.shape)
        (ya * grad).sum().backward()
        (yb * grad).sum().backward()
        assert torch.equal(ya, yb) and torch.equal(a.grad, b.grad), fn.__name__
        with torch.no_grad():
            assert torch.equal(split_as_reference(fn, x), yb.detach()), fn.__name__
    assert reference_pieces(100) == [(0, 100)]
    assert reference_pieces(120000) == [(0, 32768), (32768, 60000), (60000, 92768), (92768, 120000)]
