"""Dropout with cheaper mask samplers than torch's on CPU.

torch's CPU Bernoulli sampler draws one Mersenne-Twister number per element through a
generic distribution object; in a VQ-BeT training step its 19 dropout masks cost more than
all attention maths. Two cheaper ones:

- ``keep_mask``: one int32 from torch's global generator per two elements (~4x faster than
  torch's), p resolved to 2^-15; used on other devices and where the C kernels are off;
- the C kernel ``kernels/dropout.c`` (CPU float32 / bfloat16 tensors, where it compiles): a
  counter-based mask (splitmix64 of a seed and the element's index, p resolved to 2^-16)
  applied in one pass and regenerated from the seed in the backward pass, so no mask is
  stored. The seed is one draw from torch's global generator, so seeding, checkpointed RNG
  state and resumes work as with ``keep_mask``.

The two give different masks for one seed (the same distribution): a run's bits depend on
whether the kernels were used (opt-in: ``DRIVEBET_KERNELS=1``).
"""

from __future__ import annotations

import ctypes
import math

import torch
from torch import nn

from drivebet.model import kernels

_KEEP_BITS = 15                     # resolution of the dropout probability: 2^-15
_FIELD = (1 << _KEEP_BITS) - 1
KERNEL_BITS = 16                    # the C kernel's resolution: 2^-16


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, u64, u32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_uint64, ctypes.c_uint32
    lib.dropout_mask.argtypes = [p, i64, u64, u32, ctypes.c_int]
    lib.dropout_apply.argtypes = [p, p, i64, u64, u32, ctypes.c_float, ctypes.c_int, ctypes.c_int]
    lib.dropout_mask.restype = lib.dropout_apply.restype = None


def _kernel(*tensors: torch.Tensor) -> ctypes.CDLL | None:
    return kernels.for_tensors("dropout", _declare, *tensors)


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


def _seed() -> int:
    """One draw from torch's global generator: the seed of a kernel mask."""
    return int(torch.randint(0, 2 ** 62, (), dtype=torch.int64))


def _threshold(p: float) -> int:
    return round(p * (1 << KERNEL_BITS))


def fast_keep_mask(shape: torch.Size | tuple[int, ...], p: float) -> torch.Tensor:
    """A keep mask as ``keep_mask`` gives, from the C kernel where it is available (p to 2^-16)."""
    lib = _kernel()
    if lib is None:
        return keep_mask(shape, p)
    keep = torch.empty(shape, dtype=torch.bool)
    lib.dropout_mask(keep.data_ptr(), keep.numel(), _seed(), _threshold(p), kernels.threads("dropout"))
    return keep


class _KernelDropout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, seed: int, threshold: int, scale: float) -> torch.Tensor:
        x = x.detach().contiguous()
        y = torch.empty_like(x)
        lib = ctx.lib = _kernel()
        lib.dropout_apply(x.data_ptr(), y.data_ptr(), x.numel(), seed, threshold, scale, x.dtype == torch.bfloat16,
                          kernels.threads("dropout"))
        ctx.mask = (seed, threshold, scale)
        return y

    @staticmethod
    def backward(ctx, dy: torch.Tensor):
        seed, threshold, scale = ctx.mask
        g = dy.contiguous()
        dx = torch.empty_like(g)
        ctx.lib.dropout_apply(g.data_ptr(), dx.data_ptr(), g.numel(), seed, threshold, scale,
                              g.dtype == torch.bfloat16, kernels.threads("dropout"))
        return dx, None, None, None


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Inverted dropout (as ``F.dropout``) with one of the cheaper samplers (module docstring)."""
    if not training or p == 0.0:
        return x
    if _kernel(x) is not None:
        return _KernelDropout.apply(x, _seed(), _threshold(p), 1.0 / (1.0 - p))
    return x * keep_mask(x.shape, p).to(x.device) * (1.0 / (1.0 - p))


class Dropout(nn.Module):
    """``nn.Dropout`` drawing its mask with the cheaper samplers of ``dropout``."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)
