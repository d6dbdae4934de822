"""The pooled object encoder's masked max (``ObjectSetEncoder``) as a C kernel (``kernels/pool.c``).

torch's max over the object axis of a (B, K, D) bf16 tensor, with its index-scattering
backward, cost ~1.5 ms of a ~50 ms VQ-BeT training step on 2 cores; the kernel needs a small
fraction of it. Same function as the torch code in ``ObjectSetEncoder.forward``: the channel-wise
max over present objects (0 where none is present), its gradient to the winning object only
(the first of equal ones).
"""

from __future__ import annotations

import ctypes

import torch

from drivebet.model import kernels


def _declare(lib: ctypes.CDLL) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.pool_max_forward.argtypes = [p, p, p, p, ctypes.c_int, i64, i64, i64]
    lib.pool_max_backward.argtypes = [p, p, p, ctypes.c_int, i64, i64, i64]
    lib.pool_max_forward.restype = lib.pool_max_backward.restype = None


def _kernel(*tensors: torch.Tensor) -> ctypes.CDLL | None:
    return kernels.for_tensors("pool", _declare, *tensors)


def pool_available(*tensors: torch.Tensor) -> bool:
    """Whether ``masked_max_pool`` can run here, for these tensors (``kernels.for_tensors``)."""
    return _kernel(*tensors) is not None


class _MaskedMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, tok: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        t = tok.detach().contiguous()
        present = mask.to(torch.uint8).contiguous()
        b, k, d = t.shape
        out = torch.empty(b, 1, d, dtype=t.dtype)
        arg = torch.empty(b, d, dtype=torch.int32)
        bf16 = t.dtype == torch.bfloat16
        lib = ctx.lib = _kernel()
        lib.pool_max_forward(t.data_ptr(), present.data_ptr(), out.data_ptr(), arg.data_ptr(), bf16, b, k, d)
        ctx.save_for_backward(arg)
        ctx.shape = (b, k, d, t.dtype)
        return out

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        (arg,) = ctx.saved_tensors
        b, k, d, dtype = ctx.shape
        g = g.to(dtype).contiguous()
        dtok = torch.empty(b, k, d, dtype=g.dtype)
        ctx.lib.pool_max_backward(g.data_ptr(), arg.data_ptr(), dtok.data_ptr(), g.dtype == torch.bfloat16, b, k, d)
        return dtok, None


def masked_max_pool(tok: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """tok (B, K, D) float32 / bfloat16 on the CPU, mask (B, K) bool -> (B, 1, D)."""
    return _MaskedMax.apply(tok, mask)
