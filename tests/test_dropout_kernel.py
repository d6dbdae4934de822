"""The C dropout kernel (drivebet/model/kernels/dropout.c): rate, scaling, the same mask forward and
backward, bf16 rounding as torch's, seeding from torch's generator."""

import pytest
import torch

from drivebet.model import dropout as D
from drivebet.model import kernels

with kernels.only(kernels.names()):     # opt-in: built here whatever the environment says
    HAVE_KERNEL = D._kernel() is not None
pytestmark = [pytest.mark.skipif(not HAVE_KERNEL, reason=f"no dropout kernel here: "
                                 f"{kernels.unavailable_reason.get('dropout', 'kernels off')}"),
              pytest.mark.usefixtures("kernels_on")]


def test_kernel_dropout_keeps_one_minus_p_independently_and_scales_exactly():
    x = torch.randn(1000, 1001)                     # not a multiple of 4: the tail of the last word
    torch.manual_seed(0)
    y = D.dropout(x, 0.1, True)
    kept = y != 0
    assert abs(kept.float().mean().item() - 0.9) < 0.002           # 1e6 draws: sd of the rate 0.0003
    assert torch.equal(y[kept], x[kept] * (1.0 / 0.9))             # fp32 product, as torch computes it
    flat = kept.flatten().float()
    for f in range(4):                                             # each 16-bit field of a word keeps 0.9
        assert abs(flat[f::4].mean().item() - 0.9) < 0.004
    a, b = flat[0::2], flat[1::2]                                  # neighbours independent
    assert abs((a * b).mean().item() - 0.81) < 0.003
    torch.manual_seed(0)
    assert torch.equal(D.dropout(x, 0.1, True), y)                 # seeded by torch's global generator
    assert not torch.equal(D.dropout(x, 0.1, True), y)             # the next call draws a new seed


def test_kernel_dropout_backward_uses_the_forward_mask():
    x = torch.randn(37, 53, requires_grad=True)
    y = D.dropout(x, 0.3, True)
    g = torch.randn(37, 53)
    y.backward(g)
    kept = y.detach() != 0
    assert torch.equal(x.grad, torch.where(kept, g * (1.0 / 0.7), torch.zeros(())))
    assert 0.6 < kept.float().mean().item() < 0.8


def test_kernel_dropout_in_bf16_rounds_as_torch_and_mask_matches_fast_keep_mask():
    x = torch.randn(64, 130).bfloat16()
    torch.manual_seed(4)
    y = D.dropout(x, 0.25, True)
    torch.manual_seed(4)
    keep = D.fast_keep_mask((64, 130), 0.25)
    assert y.dtype == torch.bfloat16
    assert torch.equal(y, (x.float() * keep * (1.0 / 0.75)).bfloat16())
    assert torch.equal(y != 0, keep & (x != 0))


def test_dropout_with_p_zero_or_in_eval_is_the_identity():
    x = torch.randn(10, 10)
    assert D.dropout(x, 0.0, True) is x and D.dropout(x, 0.5, False) is x
