"""The fused C++ field loss (torch.ops.econsg_losses.field_forward, used by semantic.field.field_loss
on CPU tensors) against its composed-torch reference `field_loss_torch`: values and gradients,
the degenerate cases, a float64 gradcheck, and the same bits on any thread count."""

import pytest
import torch

from raster import _ext
from semantic.field import _fused_field_ops, field_loss, field_loss_torch

pytestmark = pytest.mark.skipif(_ext.module() is None, reason="C++ extension unavailable")


def _case(seed, dtype, H=30, W=20, k=6, C=12, unlabelled=0.3, missing=0.3):
    g = torch.Generator().manual_seed(seed)
    rendered = torch.randn(H, W, k, generator=g, dtype=dtype)
    labels = torch.randint(0, C, (H, W), generator=g)
    labels[torch.rand(H, W, generator=g) < unlabelled] = -1
    valid = torch.rand(H, W, generator=g) >= missing
    target = torch.randn(H, W, k, generator=g, dtype=dtype)
    text = torch.randn(C, k, generator=g, dtype=dtype)
    return rendered, labels, target, valid, text


def _both(rendered, labels, target, valid, text):
    out = []
    for fn in (field_loss, field_loss_torch):
        x = rendered.clone().requires_grad_(True)
        total, ce, l2 = fn(x, labels, target, valid, text, 0.1, 0.7, 1.3)
        (total + 0.5 * ce - 0.25 * l2).backward()
        out.append([total.detach(), ce.detach(), l2.detach(), x.grad])
    return out


@pytest.mark.parametrize("unlabelled,missing", [(0.3, 0.3), (1.0, 0.3), (0.3, 1.0), (1.0, 1.0), (0.0, 0.0)])
def test_fused_field_loss_matches_the_torch_reference(unlabelled, missing):
    rendered, labels, target, valid, text = _case(0, torch.float64, unlabelled=unlabelled, missing=missing)
    rendered[0, 0] = 0.0  # a zero latent: normalize divides by eps there
    labels[0, 0] = 3
    assert _fused_field_ops(rendered, labels, target, valid, text, 0.1) is not None
    fused, ref = _both(rendered, labels, target, valid, text)
    for a, b in zip(fused, ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_fused_field_loss_float32_is_close_to_the_reference():
    fused, ref = _both(*_case(1, torch.float32, H=120, W=160))
    for a, b in zip(fused, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_fused_field_loss_gradcheck():
    rendered, labels, target, valid, text = _case(2, torch.float64, H=6, W=5, k=4, C=5)
    x = rendered.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: field_loss(x, labels, target, valid, text, 0.2, 0.7, 1.3)[0], (x,))


def test_fused_field_loss_is_bit_identical_across_thread_counts():
    case = _case(3, torch.float32, H=240, W=320)
    old = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            results.append(_both(*case)[0])
    finally:
        torch.set_num_threads(old)
    for other in results[1:]:
        for a, b in zip(results[0], other):
            assert torch.equal(a, b)


def test_reference_path_where_the_fused_op_does_not_apply():
    rendered, labels, target, valid, text = _case(4, torch.float64)
    text = text.clone().requires_grad_(True)  # a gradient for the text: the torch path
    assert _fused_field_ops(rendered, labels, target, valid, text, 0.1) is None
    total, _, _ = field_loss(rendered, labels, target, valid, text, 0.1, 1.0, 1.0)
    total.backward()
    assert text.grad is not None and torch.isfinite(text.grad).all()


def test_fused_field_loss_rejects_a_label_beyond_the_classes_as_torch_does():
    rendered, labels, target, valid, text = _case(5, torch.float32)
    labels[2, 3] = text.shape[0]
    for fn in (field_loss, field_loss_torch):
        with pytest.raises((RuntimeError, IndexError)):
            fn(rendered, labels, target, valid, text, 0.1, 1.0, 1.0)
