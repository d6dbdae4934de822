"""MiniGPT causality and presence masking; the object-set encoder ignores absent objects."""

import pytest
import torch

from drivebet.model.config import EncoderConfig, GPTConfig
from drivebet.model.encoders import ObjectSetEncoder
from drivebet.model.gpt import MiniGPT


def _gpt() -> MiniGPT:
    torch.manual_seed(0)
    return MiniGPT(GPTConfig(n_layer=2, n_head=2, n_embd=16, dropout=0.1)).eval()


def test_gpt_is_causal_a_later_token_never_changes_earlier_outputs():
    gpt = _gpt()
    x = torch.randn(2, 7, 16)
    y = x.clone()
    y[:, 4] += torch.randn(2, 16)
    a, b = gpt(x), gpt(y)
    assert torch.equal(a[:, :4], b[:, :4])
    assert not torch.allclose(a[:, 4:], b[:, 4:])


def test_gpt_never_reads_absent_tokens():
    gpt = _gpt()
    x = torch.randn(1, 6, 16)
    present = torch.tensor([[True, True, False, True, True, True]])
    y = x.clone()
    y[:, 2] = 100.0
    a, b = gpt(x, present), gpt(y, present)
    keep = present[0].clone()
    keep[2] = False
    assert torch.allclose(a[:, keep], b[:, keep], atol=1e-6)


def test_pooled_object_encoder_ignores_absent_objects():
    torch.manual_seed(0)
    enc = ObjectSetEncoder(5, 8, EncoderConfig(hidden=16, objects="pooled"))
    objs = torch.randn(2, 4, 5)
    mask = torch.tensor([[True, True, False, False], [False, False, False, False]])
    changed = objs.clone()
    changed[:, 2:] = 50.0
    changed[1] = -7.0
    a, b = enc(objs, mask), enc(changed, mask)
    assert a.shape == (2, 1, 8)
    assert torch.equal(a, b)
    assert torch.equal(a[1], torch.zeros(1, 8))


def test_pooled_object_encoder_equals_masked_amax_in_value_and_gradient():
    """The pooled path (-inf added to absent slots, max with indices) against the textbook masked amax:
    same output, same gradients for the MLP weights and the inputs (continuous inputs: no ties),
    absent objects and empty scenes get zero gradient."""
    torch.manual_seed(0)
    enc = ObjectSetEncoder(5, 8, EncoderConfig(hidden=16, objects="pooled"))
    objs = torch.randn(6, 7, 5)
    mask = torch.rand(6, 7) < 0.5
    mask[0] = True
    mask[1] = False

    def reference(x):
        tok = enc.net(x) * mask[..., None]
        filled = tok.masked_fill(~mask[..., None], float("-inf")).amax(dim=1, keepdim=True)
        return torch.where(mask.any(dim=1)[:, None, None], filled, torch.zeros_like(filled))

    grad = torch.randn(6, 1, 8)
    results = []
    for fn in (reference, lambda x: enc(x, mask)):
        enc.zero_grad()
        x = objs.clone().requires_grad_()
        y = fn(x)
        y.backward(grad)
        results.append([y.detach(), x.grad] + [p.grad for p in enc.parameters()])
    for want, got in zip(*results, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    assert results[1][1][~mask].abs().max() == 0 and results[1][1][mask].abs().max() > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_pooled_max_kernel_equals_the_torch_pool_in_value_and_gradient(dtype, kernels_on):
    """The C masked max (drivebet/model/pool.py) against the torch code it replaces on the CPU, on
    distinct values (exact in bf16: no ties), with absent objects and an empty scene."""
    from drivebet.model import kernels, pool

    if not pool.pool_available():
        pytest.skip("no pool kernel here")
    torch.manual_seed(0)
    enc = ObjectSetEncoder(5, 8, EncoderConfig(hidden=16, objects="pooled"))
    values = (torch.randperm(6 * 7 * 8).float() - 150.0) / 8.0                   # distinct, exact in bf16
    tok = values.view(6, 7, 8).to(dtype)
    mask = torch.rand(6, 7) < 0.5
    mask[0] = True
    mask[1] = False
    g = torch.randn(6, 1, 8).to(dtype)
    got_tok = tok.clone().requires_grad_()
    got = pool.masked_max_pool(got_tok, mask)
    got.backward(g)
    enc.net = torch.nn.Identity()                                                 # the torch pool on tok itself
    want_tok = tok.clone().requires_grad_()
    with kernels.only([]):
        want = enc(want_tok, mask)
    want.backward(g)
    assert got.dtype == dtype and torch.equal(got, want)
    assert torch.equal(got_tok.grad, want_tok.grad)
    assert torch.equal(got[1], torch.zeros(1, 8, dtype=dtype))
