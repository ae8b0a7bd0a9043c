"""One step of torch's fused CPU Adam, without torch.optim's per-step Python.

`torch.optim.Adam(fused=True).step()` ends in one `torch._fused_adam_` call per (device, dtype)
group, but first walks every param group in Python (state lookups, hyper-parameter checks,
grouping tensors by device and dtype): on the 2-core machine that walk took about as long as the
kernel over 20k Gaussians. `step` makes the same kernel calls, with the same arguments, in the
same order, on the state torch.optim created: the parameters and moments come out bit for bit as
`optimizer.step()` leaves them (tests/gaussians/test_adam.py), and the optimizer object stays the
one densification edits. Anything the fast path does not cover (a group whose state torch.optim
has not created yet, amsgrad, weight decay, maximize, a non-fused optimizer, gradients on another
device or dtype than their parameter) goes through `optimizer.step()` itself.
"""

from __future__ import annotations

import torch

REGION = "adam_step"
"""The profiler region of a step (bench/profile.py counts it as optimizer time)."""


def _fast_args(optimizer: torch.optim.Optimizer) -> list[tuple] | None:
    """Per param group: (params, grads, exp_avgs, exp_avg_sqs, steps, lr, beta1, beta2, eps), or
    None when any group needs torch.optim's own step."""
    if not isinstance(optimizer, torch.optim.Adam):
        return None
    calls = []
    for group in optimizer.param_groups:
        if not group.get("fused") or group.get("amsgrad") or group.get("maximize") or group.get("weight_decay", 0.0) != 0.0 \
                or group.get("differentiable") or group.get("capturable") or group.get("decoupled_weight_decay", False):
            return None
        params, grads, avgs, sqs, steps = [], [], [], [], []
        for p in group["params"]:
            if p.grad is None:
                continue
            state = optimizer.state.get(p)
            if not state or "exp_avg" not in state or "step" not in state:
                return None  # torch.optim creates the state on a parameter's first step
            g = p.grad
            if g.is_sparse or g.device != p.device or g.dtype != p.dtype or p.device.type != "cpu":
                return None
            params.append(p)
            grads.append(g)
            avgs.append(state["exp_avg"])
            sqs.append(state["exp_avg_sq"])
            steps.append(state["step"])
        if not params:
            continue
        if len({(p.device, p.dtype) for p in params}) != 1:
            return None  # torch groups these by device and dtype: one call per group
        lr = group["lr"]
        if isinstance(lr, torch.Tensor):
            return None
        beta1, beta2 = group["betas"]
        if isinstance(beta1, torch.Tensor) or isinstance(beta2, torch.Tensor):
            return None
        calls.append((params, grads, avgs, sqs, steps, lr, float(beta1), float(beta2), float(group["eps"])))
    return calls


def step(optimizer: torch.optim.Optimizer) -> None:
    """`optimizer.step()` for torch's fused CPU Adam, bit for bit, with less Python per step."""
    with torch.profiler.record_function(REGION):
        calls = _fast_args(optimizer)
        if calls is None:
            optimizer.step()
            return
        with torch.no_grad():
            for params, grads, avgs, sqs, steps, lr, beta1, beta2, eps in calls:
                torch._foreach_add_(steps, 1)
                torch._fused_adam_(params, grads, avgs, sqs, [], steps, amsgrad=False, lr=lr, beta1=beta1,
                                   beta2=beta2, weight_decay=0.0, eps=eps, maximize=False,
                                   grad_scale=None, found_inf=None)
