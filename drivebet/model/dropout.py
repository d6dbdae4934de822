"""Dropout with a cheaper mask sampler than torch's on CPU.

torch's CPU Bernoulli sampler draws one Mersenne-Twister number per element through a
generic distribution object; in a VQ-BeT training step its 19 dropout masks cost more than
all attention maths. ``keep_mask`` draws one int32 per two elements instead (~4x faster),
from torch's global generator, so seeding and checkpointed RNG state work as before.
"""

from __future__ import annotations

import math

import torch
from torch import nn

_KEEP_BITS = 15                     # resolution of the dropout probability: 2^-15
_FIELD = (1 << _KEEP_BITS) - 1


def keep_mask(shape: torch.Size | tuple[int, ...], p: float) -> torch.Tensor:
    """Bool tensor of ``shape``, each entry True with probability 1 - p (p rounded to 2^-15).

    Draws one int32 from torch's global generator per two entries (``random_`` on int32 is
    uniform over [0, 2^31)): bits 0-14 and bits 16-30 are two independent 15-bit uniforms u,
    and u_high >= t is r >= t * 2^16, so the high half needs no shift or mask.
    """
    n = math.prod(shape)
    t = round(p * (1 << _KEEP_BITS))
    r = torch.empty((n + 1) // 2, dtype=torch.int32).random_()                 # (ceil(n/2),)
    return torch.cat([(r & _FIELD) >= t, r >= t << (_KEEP_BITS + 1)])[:n].view(shape)


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Inverted dropout (as ``F.dropout``) with the cheaper ``keep_mask`` sampler."""
    if not training or p == 0.0:
        return x
    return x * keep_mask(x.shape, p).to(x.device) * (1.0 / (1.0 - p))


class Dropout(nn.Module):
    """``nn.Dropout`` drawing its mask with ``keep_mask``."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)
