"""Focal loss against hand-computed values; code-head conditioning and sampling rules."""

import math

import pytest
import torch

from drivebet.model.config import HeadConfig, RVQConfig
from drivebet.model.heads import CodeHeads, focal_loss


def test_focal_loss_equals_hand_computed_values():
    logits = torch.tensor([[0.0, math.log(3.0)], [0.0, math.log(3.0)]])   # p = (1/4, 3/4)
    # target 1: p_t = 3/4 -> (1/4)^2 * -ln(3/4) = 0.0179801; target 0: p_t = 1/4 -> (3/4)^2 * ln 4 = 0.7797905
    assert float(focal_loss(logits[:1], torch.tensor([1]), 2.0)) == pytest.approx(0.0179801, abs=1e-6)
    assert float(focal_loss(logits[1:], torch.tensor([0]), 2.0)) == pytest.approx(0.7797905, abs=1e-6)
    assert float(focal_loss(logits, torch.tensor([1, 0]), 2.0)) == pytest.approx((0.0179801 + 0.7797905) / 2, abs=1e-6)
    # gamma 0 is cross-entropy
    assert float(focal_loss(logits, torch.tensor([1, 0]), 0.0)) == pytest.approx((math.log(4 / 3) + math.log(4)) / 2, abs=1e-6)


def _heads(sequential: bool) -> CodeHeads:
    torch.manual_seed(0)
    return CodeHeads(8, 12, 3, RVQConfig(codebook_size=5), HeadConfig(hidden=16, sequential=sequential)).eval()


def test_sequential_secondary_head_reads_the_primary_code():
    h = torch.randn(1, 8)
    for sequential, changes in ((True, True), (False, False)):
        heads = _heads(sequential)
        a = heads.code_logits(h, 1, torch.tensor([[0, 0]]))
        b = heads.code_logits(h, 1, torch.tensor([[3, 0]]))
        assert (not torch.equal(a, b)) == changes


def test_top1_sampling_equals_greedy_and_probabilities_are_the_models():
    heads = _heads(True)
    h = torch.randn(4, 8)
    greedy, p_greedy = heads.sample(h, 3, True, 1.0, None, None)
    top1, p_top1 = heads.sample(h, 3, False, 0.7, 1, torch.Generator().manual_seed(0))
    assert torch.equal(greedy, top1)
    assert torch.allclose(p_greedy, p_top1)
    logits0 = heads.code_logits(h, 0, greedy[::3])
    assert torch.allclose(p_greedy[::3] <= logits0.softmax(-1).max(-1).values, torch.ones(4, dtype=torch.bool))


def test_seeded_sampling_is_reproducible_and_varies_with_the_seed():
    heads = _heads(True)
    h = torch.zeros(1, 8)
    a, _ = heads.sample(h, 64, False, 2.0, None, torch.Generator().manual_seed(1))
    b, _ = heads.sample(h, 64, False, 2.0, None, torch.Generator().manual_seed(1))
    c, _ = heads.sample(h, 64, False, 2.0, None, torch.Generator().manual_seed(2))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.unique(a[:, 0]).numel() > 1
