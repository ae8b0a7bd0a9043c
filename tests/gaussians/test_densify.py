import numpy as np
import pytest
import torch

from gaussians import densify as dc
from gaussians.model import GaussianModel
from gaussians.train import TrainConfig, make_optimizer


def toy(n: int = 10):
    """Gaussians on a line; even ones small (0.001), odd ones large (0.1); extent 1."""
    pts = np.stack([np.arange(n) * 1.0, np.zeros(n), np.zeros(n)], axis=1)
    m = GaussianModel.from_points(pts, np.full((n, 3), 0.5), 1, init_opacity=0.5)
    with torch.no_grad():
        m.log_scales[:] = torch.log(torch.where(torch.arange(n) % 2 == 0, 0.001, 0.1))[:, None]
    opt = make_optimizer(m, TrainConfig(), extent=1.0)
    # give Adam some state so its bookkeeping can be checked
    loss = (m.means ** 2).sum() + m.sh().sum() + m.opacity_logits.sum() + m.log_scales.sum() + m.quats.sum()
    loss.backward()
    opt.step()
    opt.zero_grad()
    with torch.no_grad():
        m.sh_dc[:, 0, 0] = torch.arange(n, dtype=torch.float32)  # an id to follow the Gaussians by
        m.log_scales[:] = torch.log(torch.where(torch.arange(n) % 2 == 0, 0.001, 0.1))[:, None]
    return m, opt


def stats_with(grads: list[float]) -> dc.GradStats:
    s = dc.GradStats(len(grads))
    s.grad_accum = torch.tensor(grads)
    s.count = torch.ones(len(grads))
    return s


def test_schedule_scales_with_the_run_length():
    s = dc.DensifySchedule.scaled(30_000)
    assert (s.start, s.stop, s.interval, s.opacity_reset_interval) == (500, 15_000, 100, 3_000)
    s = dc.DensifySchedule.scaled(1_500, min_interval=10)
    assert (s.start, s.stop, s.interval, s.opacity_reset_interval) == (25, 750, 10, 150)
    runs = [it for it in range(1_500) if s.densify_now(it)]
    assert runs[0] == 29 and runs[-1] == 749 and len(runs) == 73
    assert dc.DensifySchedule.scaled(1_000, reset_frac=0).reset_now(99) is False


def test_grad_stats_use_ndc_units_and_only_visible():
    s = dc.GradStats(3)
    s.update(torch.tensor([[1e-4, 0.0], [0.0, 1e-4], [5.0, 5.0]]), torch.tensor([3, 2, 0]), width=200, height=100)
    s.update(torch.tensor([[3e-4, 0.0], [0.0, 1e-4], [5.0, 5.0]]), torch.tensor([4, 0, 0]), width=200, height=100)
    assert torch.allclose(s.mean_grad(), torch.tensor([0.02, 0.005, 0.0]))
    assert s.count.tolist() == [2, 1, 0] and s.max_radii.tolist() == [4, 2, 0]


def test_clone_small_split_large_and_carry_adam_state():
    m, opt = toy(10)
    before = {g["name"]: opt.state[g["params"][0]]["exp_avg"].clone() for g in opt.param_groups}
    grads = [0.0] * 10
    grads[2] = grads[3] = grads[4] = 1e-3  # small 2, 4 -> clone; large 3 -> split
    rep = dc.densify_and_prune(m, opt, stats_with(grads), grad_threshold=2e-4, extent=1.0,
                               generator=torch.Generator().manual_seed(0))
    assert (rep.cloned, rep.split, rep.pruned, rep.num_gaussians) == (2, 1, 0, 10 + 2 + 1)
    ids = m.sh_dc[:, 0, 0].detach()
    # untouched originals first (3 removed), then clones of 2 and 4, then the two halves of 3
    assert ids.tolist() == [0, 1, 2, 4, 5, 6, 7, 8, 9, 2, 4, 3, 3]
    scales = m.scales().detach()
    assert torch.allclose(scales[-2:], torch.full((2, 3), 0.1 / 1.6))
    assert torch.allclose(scales[-4:-2], torch.full((2, 3), 0.001))
    assert (m.means[-2:, 0] - 3.0).abs().max() < 0.5 and not torch.equal(m.means[-1], m.means[-2])
    for g in opt.param_groups:
        p = g["params"][0]
        assert getattr(m, g["name"]) is p and p.shape[0] == 13
        st = opt.state[p]["exp_avg"]
        keep = [0, 1, 2, 4, 5, 6, 7, 8, 9]
        assert torch.equal(st[:9], before[g["name"]][keep])
        assert torch.count_nonzero(st[9:]) == 0
    # the optimizer still steps the new tensors
    (m.means ** 2).sum().backward()
    opt.step()


def test_prune_transparent_and_after_reset_large():
    m, opt = toy(6)
    with torch.no_grad():
        m.opacity_logits[1] = -10.0  # opacity 4.5e-5 < 0.005
    rep = dc.densify_and_prune(m, opt, stats_with([0.0] * 6), 2e-4, extent=1.0)
    assert rep.pruned == 1 and m.num_gaussians == 5
    rep = dc.densify_and_prune(m, opt, stats_with([0.0] * 5), 2e-4, extent=0.5, prune_large=True, max_world_size=0.1)
    # large ones (scale 0.1 > 0.1 * 0.5): ids 3, 5 remain of the odd ones after pruning 1
    assert rep.pruned == 2 and m.sh_dc[:, 0, 0].tolist() == [0, 2, 4]


def test_cap_keeps_highest_gradients():
    m, opt = toy(10)
    grads = [1e-3 * (i + 1) for i in range(10)]
    rep = dc.densify_and_prune(m, opt, stats_with(grads), 2e-4, extent=1.0, max_gaussians=13)
    assert rep.cloned + rep.split == 3 and m.num_gaussians == 13
    ids = m.sh_dc[:, 0, 0].tolist()
    # 8 (small) cloned, 7 and 9 (large) split: each of the top three appears twice
    assert sorted(ids) == [0, 1, 2, 3, 4, 5, 6, 7, 7, 8, 8, 9, 9]


def test_opacity_reset_caps_and_zeroes_moments():
    m, opt = toy(4)
    with torch.no_grad():
        m.opacity_logits[0] = -8.0
    dc.reset_opacity(m, opt, 0.01)
    op = m.opacities().detach()
    assert torch.allclose(op[1:], torch.full((3,), 0.01)) and op[0] < 0.01
    g = next(g for g in opt.param_groups if g["name"] == "opacity_logits")
    assert g["params"][0] is m.opacity_logits
    assert torch.count_nonzero(opt.state[m.opacity_logits]["exp_avg"]) == 0


def test_never_prunes_everything():
    m, opt = toy(3)
    with torch.no_grad():
        m.opacity_logits[:] = -20.0
    dc.densify_and_prune(m, opt, stats_with([0.0] * 3), 2e-4, extent=1.0)
    assert m.num_gaussians == 1


def test_camera_extent():
    c = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 0]])
    assert dc.camera_extent(c) == pytest.approx(1.1)
    assert dc.camera_extent(torch.zeros(1, 3)) == 1.0


@pytest.mark.parametrize("prune_large,max_screen,cap", [(False, 0.0, 0), (True, 0.0, 0), (True, 3.0, 0), (False, 0.0, 290)])
def test_one_pass_equals_clone_split_prune_bit_for_bit(prune_large, max_screen, cap):
    """densify_and_prune gathers once; the 3DGS sequence (clone, split, prune, each rebuilding every
    tensor) is its reference: same Gaussians in the same order, same Adam moments, to the bit."""
    def setup():
        g = torch.Generator().manual_seed(3)
        n = 200
        pts = torch.randn(n, 3, generator=g).numpy()
        m = GaussianModel.from_points(pts, torch.rand(n, 3, generator=g).numpy(), 2, init_opacity=0.5)
        with torch.no_grad():
            m.log_scales[:] = torch.log(torch.rand(n, 3, generator=g) * 0.05 + 1e-3)
            m.opacity_logits[:] = torch.randn(n, generator=g) * 3
            m.quats[:] = torch.randn(n, 4, generator=g)
            m.sh_rest[:] = torch.randn(m.sh_rest.shape, generator=g)
        opt = make_optimizer(m, TrainConfig(), extent=1.0)
        loss = (m.means ** 3).sum() + (m.sh() ** 2).sum() + m.opacity_logits.sum() + m.log_scales.sum() + m.quats.sum()
        loss.backward()
        opt.step()
        opt.zero_grad()
        stats = dc.GradStats(n)
        stats.grad_accum = torch.rand(n, generator=g) * 1e-3
        stats.count = torch.ones(n)
        stats.max_radii = torch.rand(n, generator=g) * 6
        return m, opt, stats

    out = []
    for fn in (dc.densify_and_prune, dc.densify_and_prune_stepwise):
        m, opt, stats = setup()
        rep = fn(m, opt, stats, 2e-4, extent=1.0, percent_dense=0.02, min_opacity=0.1, prune_large=prune_large,
                 max_world_size=0.04, max_screen_size=max_screen, max_gaussians=cap,
                 generator=torch.Generator().manual_seed(7))
        state = {g["name"]: {k: opt.state[g["params"][0]][k] for k in ("exp_avg", "exp_avg_sq")} for g in opt.param_groups}
        assert all(g["params"][0] is getattr(m, g["name"]) for g in opt.param_groups)
        out.append((rep, {k: v.detach() for k, v in m.params_dict().items()}, state))
    (rep_a, pa, sa), (rep_b, pb, sb) = out
    assert rep_a == rep_b and rep_a.cloned > 0 and rep_a.split > 0 and rep_a.pruned > 0
    for name in pa:
        assert torch.equal(pa[name], pb[name]), name
        for k in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[name][k], sb[name][k]), (name, k)
