"""The C++ EWA projection (raster/csrc/project.cpp) against the PyTorch reference `project_torch`, and its
batched kernel against its per-Gaussian one, bit for bit."""

from __future__ import annotations

import pytest
import torch

from raster import _ext
from raster.project import project, project_torch
from raster_scenes import camera, mixed_scene

pytestmark = pytest.mark.skipif(_ext.module() is None, reason="the C++ extension did not build")


def _grads(fn, s, W, H, seed=0):
    leaves = [s[k].detach().clone().requires_grad_(True) for k in ("means", "quats", "scales")]
    p = fn(*leaves, s["viewmat"], s["K"], W, H)
    g = torch.Generator().manual_seed(seed)
    visible = (p.radii > 0).to(p.depths.dtype)
    w2, w3, w1 = (torch.randn(t.shape, generator=g, dtype=t.dtype) for t in (p.means2d, p.conics, p.depths))
    # the rasterisers only read visible Gaussians, so only their outputs carry gradient
    loss = ((p.means2d * w2).sum(1) * visible + (p.conics * w3).sum(1) * visible + p.depths * w1 * visible).sum()
    loss.backward()
    return p, [t.grad for t in leaves]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_values_and_gradients_match_the_torch_reference(seed):
    W, H = 70, 45
    s = mixed_scene(300, 3, W, H, seed=seed)  # float64, some behind the camera and off screen
    a, ga = _grads(project, s, W, H, seed)
    b, gb = _grads(project_torch, s, W, H, seed)
    assert 0 < int((b.radii > 0).sum()) < 300
    assert torch.equal(a.radii, b.radii)
    visible = b.radii > 0
    assert torch.equal(a.tile_rect[visible], b.tile_rect[visible])
    for x, y in ((a.means2d, b.means2d), (a.conics, b.conics), (a.depths, b.depths)):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-10)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, rtol=1e-8, atol=1e-9)


def test_float32_agrees_with_the_reference():
    W, H = 64, 48
    s = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in mixed_scene(400, 3, W, H, seed=5).items()}
    a, ga = _grads(project, s, W, H)
    b, gb = _grads(project_torch, s, W, H)
    assert (a.radii != b.radii).sum() <= 2  # ceil() of a float32 value at an integer may differ
    torch.testing.assert_close(a.means2d, b.means2d, rtol=1e-4, atol=1e-3)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, rtol=2e-3, atol=2e-3 * float(y.abs().max()))


def test_gradcheck_float64():
    W, H = 20, 18
    viewmat, K = camera(W, H)
    g = torch.Generator().manual_seed(3)
    means = torch.stack([torch.rand(6, generator=g, dtype=torch.float64) - 0.5,
                         torch.rand(6, generator=g, dtype=torch.float64) - 0.5,
                         2.0 + torch.rand(6, generator=g, dtype=torch.float64)], -1).requires_grad_(True)
    quats = torch.randn(6, 4, generator=g, dtype=torch.float64).requires_grad_(True)
    scales = (0.05 + 0.2 * torch.rand(6, 3, generator=g, dtype=torch.float64)).requires_grad_(True)

    def f(m, q, sc):
        p = project(m, q, sc, viewmat, K, W, H)
        return p.means2d, p.conics, p.depths

    assert torch.autograd.gradcheck(f, (means, quats, scales), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_a_camera_that_needs_gradient_takes_the_torch_path():
    W, H = 32, 24
    s = mixed_scene(20, 3, W, H, seed=1)
    viewmat = s["viewmat"].clone().requires_grad_(True)
    p = project(s["means"], s["quats"], s["scales"], viewmat, s["K"], W, H)
    p.means2d.sum().backward()
    assert viewmat.grad is not None and torch.isfinite(viewmat.grad).all()


def _rotated_scene(n: int, W: int, H: int, seed: int, dtype):
    """Gaussians seen by a camera with a general rotation (no zero entries: an axis-aligned or
    one-axis camera zeroes products, and a kernel that rounds them differently can still agree),
    some behind it, some on the near plane, many outside the field of view, some tiny."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(4, generator=g, dtype=torch.float64)
    w, x, y, z = (q / q.norm()).tolist()
    R = torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]], dtype=torch.float64)
    t = torch.randn(3, generator=g, dtype=torch.float64)
    viewmat = torch.eye(4, dtype=torch.float64)
    viewmat[:3, :3], viewmat[:3, 3] = R, t
    f = W * (0.6 + float(torch.rand(1, generator=g)))
    K = torch.tensor([[f, 0, W / 2 + 3.3], [0, 1.01 * f, H / 2 - 2.1], [0, 0, 1]], dtype=torch.float64)
    cam = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor([1.5, 1.2, 1.0], dtype=torch.float64)
    cam[:, 2] = 3 * cam[:, 2].abs() + 0.3
    k = n // 10
    cam[:k, 2] = -cam[:k, 2]  # behind the camera
    cam[k:2 * k, 2] = 0.005 + 0.01 * torch.rand(k, generator=g, dtype=torch.float64)  # about the near plane
    scales = torch.exp(torch.randn(n, 3, generator=g, dtype=torch.float64) - 2.5)
    scales[2 * k:3 * k] *= 1e-4
    ins = [(cam - t) @ R, torch.randn(n, 4, generator=g, dtype=torch.float64), scales]
    grads = [torch.randn(n, c, generator=g, dtype=torch.float64) for c in (2, 3)] + [torch.randn(n, generator=g, dtype=torch.float64)]
    cast = lambda ts: [v.to(dtype).contiguous() for v in ts]  # noqa: E731
    return cast(ins), viewmat.to(dtype), K.to(dtype), cast(grads)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_batched_kernel_equals_the_per_gaussian_one_under_rotated_cameras(dtype):
    """Every output and gradient of the batched kernel equals the per-Gaussian kernel's bit for bit
    (their compilers fuse a * b + c in different places unless the batched code is written for it)."""
    ops = torch.ops.econsg_project
    W, H = 160, 120
    for seed in range(3):
        ins, viewmat, K, grads = _rotated_scene(1003, W, H, seed, dtype)  # not a multiple of a batch
        fwd = ops.forward(*ins, viewmat, K, W, H, 0.01)
        ref = ops.forward_single(*ins, viewmat, K, W, H, 0.01)
        radii = ref[3]
        assert 0 < int((radii > 0).sum()) < 1003 * 0.8  # culled, off-screen and visible ones
        for name, a, b in zip(("means2d", "conics", "depths", "radii", "rect"), fwd, ref):
            assert torch.equal(a, b), f"{name} differs (seed {seed})"
        bwd = ops.backward(*ins, viewmat, K, W, H, 0.01, *grads)
        ref = ops.backward_single(*ins, viewmat, K, W, H, 0.01, *grads)
        for name, a, b in zip(("means", "quats", "scales"), bwd, ref):
            assert torch.equal(a, b), f"the gradient of {name} differs (seed {seed})"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_same_bits_on_any_thread_count(dtype):
    """40k Gaussians (the demo's count) split over the threads: every output and gradient is the
    same on 1, 2 and 3 threads (each Gaussian is computed on its own)."""
    W, H = 160, 120
    s = mixed_scene(40000, 3, W, H, seed=4, dtype=dtype)
    before = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            p, grads = _grads(project, s, W, H, seed=4)
            runs.append([p.means2d, p.conics, p.depths, p.radii, p.tile_rect, *grads])
    finally:
        torch.set_num_threads(before)
    for run in runs[1:]:
        for a, b in zip(run, runs[0]):
            assert torch.equal(a, b)
