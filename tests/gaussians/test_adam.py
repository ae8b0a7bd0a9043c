"""gaussians/adam.py: the fast step equals torch.optim's fused Adam step bit for bit."""

import pytest
import torch

from gaussians import adam
from gaussians.train import make_optimizer
from gaussians.config import TrainConfig
from gaussians.model import GaussianModel


def _model(n: int, seed: int) -> GaussianModel:
    g = torch.Generator().manual_seed(seed)
    return GaussianModel(torch.randn(n, 3, generator=g), torch.randn(n, 3, generator=g) - 3,
                         torch.randn(n, 4, generator=g), torch.randn(n, generator=g),
                         torch.randn(n, 1, 3, generator=g), 0.1 * torch.randn(n, 15, 3, generator=g), 3)


def _grads(model: GaussianModel, it: int) -> None:
    g = torch.Generator().manual_seed(100 + it)
    for p in model.parameters():
        p.grad = torch.randn(p.shape, generator=g) * 10.0 ** float(torch.randint(-6, 1, (), generator=g))


@pytest.mark.parametrize("threads", [1, 2])
def test_step_equals_torch_optim(threads):
    """Twelve steps from a fresh optimizer (the first goes through torch.optim, which creates the
    state), with a learning-rate change, a parameter without a gradient in one step, and a
    densification-like swap of the state in between: every parameter and moment equal."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        ours, ref = _model(40001, 0), _model(40001, 0)
        opt_ours, opt_ref = (make_optimizer(m, TrainConfig(), 2.5) for m in (ours, ref))
        for it in range(12):
            for m in (ours, ref):
                _grads(m, it)
                if it == 5:
                    m.quats.grad = None
            for opt in (opt_ours, opt_ref):
                opt.param_groups[0]["lr"] = 1e-3 / (it + 1)
            assert (adam._fast_args(opt_ours) is None) == (it == 0)  # the fast path from step 2 on
            adam.step(opt_ours)
            opt_ref.step()
            if it == 7:  # densify replaces a tensor and its state (gaussians/densify.py)
                for m, opt in ((ours, opt_ours), (ref, opt_ref)):
                    group = next(g for g in opt.param_groups if g["name"] == "opacity_logits")
                    old = group["params"][0]
                    state = opt.state.pop(old)
                    new = torch.nn.Parameter(torch.cat([old.detach(), old.detach()[:7]]))
                    state["exp_avg"] = torch.cat([state["exp_avg"], torch.zeros(7)])
                    state["exp_avg_sq"] = torch.cat([state["exp_avg_sq"], torch.zeros(7)])
                    group["params"][0] = new
                    opt.state[new] = state
                    m.opacity_logits = new
        for (name, a), b in zip(ours.named_parameters(), ref.parameters()):
            assert torch.equal(a, b), name
            sa, sb = opt_ours.state[a], opt_ref.state[b]
            for key in ("exp_avg", "exp_avg_sq", "step"):
                assert torch.equal(sa[key], sb[key]), (name, key)
    finally:
        torch.set_num_threads(before)


def test_uncovered_optimizers_go_through_torch():
    """Non-fused Adam, amsgrad, SGD and a fused Adam before its first step (no state yet) are
    left to torch.optim; the step still happens."""
    p = torch.nn.Parameter(torch.ones(5))
    p.grad = torch.ones(5)
    for opt in (torch.optim.Adam([p], lr=0.1), torch.optim.Adam([p], lr=0.1, fused=True, amsgrad=True),
                torch.optim.SGD([p], lr=0.1), torch.optim.Adam([p], lr=0.1, fused=True)):
        assert adam._fast_args(opt) is None
    fused = torch.optim.Adam([p], lr=0.1, fused=True)
    adam.step(fused)  # the first step: torch.optim creates the state
    assert torch.allclose(p.detach(), torch.full((5,), 0.9))
    assert adam._fast_args(fused) is not None
