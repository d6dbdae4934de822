"""Multi-head causal self-attention of the last ``queries`` positions, from the fused qkv projection.

Two implementations of one function:

- ``attention_torch``: the textbook form (split heads, q k^T / sqrt(E), mask, softmax, dropout,
  times v); runs anywhere, in the autocast dtype;
- ``attention_fused``: the same in one C pass per direction (``kernels/attention.c``) for CPU
  tensors, reading and writing bf16 or fp32 as given, with the maths in fp32. A VQ-BeT sequence
  has 4 tokens: torch spends the attention's time on ~15 small ops and 3x20 batched matrix
  products (~2.2 ms per layer forward + backward in a stage-2 step on 2 cores, about a fifth of
  the step); the kernel needs about a third of that.

``attention`` picks the fused one where it applies (CPU, the kernel compiled, <= 64 tokens).
The fused one draws its attention-dropout mask with ``dropout.fast_keep_mask`` (the C mask
kernel); given the same mask both compute the same function and differ only by rounding (the
fused one does the products in fp32 also under bf16 autocast).
"""

from __future__ import annotations

import ctypes
import math

import torch

from drivebet.model import kernels
from drivebet.model.dropout import dropout, fast_keep_mask

MAX_TOKENS = 64           # MAXL in kernels/attention.c
MAX_WIDTH = 1024          # MAXD there
_ptr = ctypes.c_void_p
_i64 = ctypes.c_int64


def _declare(lib: ctypes.CDLL) -> None:
    lib.attention_forward.argtypes = [_ptr, _ptr, _ptr, ctypes.c_float, _ptr, _ptr, ctypes.c_int, _i64, _i64, _i64,
                                      _i64, _i64, _ptr, ctypes.c_int]
    lib.attention_backward.argtypes = [_ptr, _ptr, ctypes.c_float, _ptr, _ptr, _ptr, ctypes.c_int, _i64, _i64, _i64,
                                       _i64, _i64, _ptr, ctypes.c_int]
    lib.attention_forward.restype = lib.attention_backward.restype = None


def _kernel(*tensors: torch.Tensor) -> ctypes.CDLL | None:
    return kernels.for_tensors("attention", _declare, *tensors)


def _workspace(threads: int, n: int, width: int) -> torch.Tensor:
    """The kernels' fp32 scratch: one sample's qkv and its gradient per thread."""
    return torch.empty(threads, 2 * n * 3 * width)


def fused_available(*tensors: torch.Tensor) -> bool:
    """Whether ``attention`` can use the C kernel here, for these tensors (see ``kernels.for_tensors``;
    the reason when not: ``kernels.unavailable_reason``)."""
    return _kernel(*tensors) is not None


def attention_torch(qkv: torch.Tensor, attend: torch.Tensor, queries: int, n_head: int, p: float,
                    training: bool, keep: torch.Tensor | None = None) -> torch.Tensor:
    """qkv (B, L, 3D) = q, k, v side by side; attend (B or 1, 1, L, L) bool, True where query i may
    read key j -> (B, queries, D), the outputs of the last ``queries`` positions. ``keep``: the
    attention-dropout mask (B, h, Q, L) to use instead of drawing one."""
    b, n, d3 = qkv.shape
    d = d3 // 3
    hd = d // n_head
    q, k, v = qkv.split(d, dim=2)
    q = q[:, n - queries:]
    q = q.reshape(b, queries, n_head, hd).transpose(1, 2)                  # (B, h, Q, E)
    k, v = (t.reshape(b, n, n_head, hd).transpose(1, 2) for t in (k, v))   # (B, h, L, E)
    att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(hd))                # (B, h, Q, L)
    att = att.masked_fill(~attend[:, :, n - queries:], float("-inf")).softmax(dim=-1)
    if keep is not None and training and p > 0.0:
        att = att * keep * (1.0 / (1.0 - p))
    else:
        att = dropout(att, p, training)
    y = att @ v                                                            # (B, h, Q, E)
    return y.transpose(1, 2).reshape(b, queries, d)                        # (B, Q, D)


class _FusedAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, qkv: torch.Tensor, attend: torch.Tensor, keep: torch.Tensor | None, keep_scale: float,
                queries: int, n_head: int) -> torch.Tensor:
        b, n, d3 = qkv.shape
        d = d3 // 3
        x = qkv.detach().contiguous()
        y = torch.empty(b, queries, d, dtype=x.dtype)
        probs = torch.empty(b, n_head, queries, n)
        lib = ctx.lib = _kernel()
        threads = kernels.threads("attention")
        work = _workspace(threads, n, d)          # kept referenced until the call returns
        lib.attention_forward(x.data_ptr(), attend.data_ptr(), None if keep is None else keep.data_ptr(), keep_scale,
                              probs.data_ptr(), y.data_ptr(), x.dtype == torch.bfloat16, b, n, queries, n_head,
                              d // n_head, work.data_ptr(), threads)
        ctx.save_for_backward(x, probs, keep)
        ctx.shape = (b, n, queries, n_head, d // n_head, keep_scale)
        return y

    @staticmethod
    def backward(ctx, dy: torch.Tensor):
        x, probs, keep = ctx.saved_tensors
        b, n, queries, n_head, hd, keep_scale = ctx.shape
        g = dy.to(x.dtype).contiguous()
        dx = torch.empty_like(x)
        threads = kernels.threads("attention")
        work = _workspace(threads, n, n_head * hd)
        ctx.lib.attention_backward(x.data_ptr(), None if keep is None else keep.data_ptr(), keep_scale,
                                   probs.data_ptr(), g.data_ptr(), dx.data_ptr(), x.dtype == torch.bfloat16, b, n,
                                   queries, n_head, hd, work.data_ptr(), threads)
        return dx, None, None, None, None, None


def attention_fused(qkv: torch.Tensor, attend: torch.Tensor, queries: int, n_head: int, p: float,
                    training: bool) -> torch.Tensor:
    """``attention_torch`` in the C kernel (CPU float32 / bfloat16 qkv, <= 64 tokens, width <= 1024, the
    kernel compiled); the output has qkv's dtype, the maths is float32 either way."""
    b, n, d3 = qkv.shape
    allowed = attend.expand(b, 1, n, n).reshape(b, n, n).to(torch.uint8).contiguous()   # (B, L, L)
    keep, scale = None, 1.0
    if training and p > 0.0:
        keep = fast_keep_mask((b, n_head, queries, n), p).view(torch.uint8)              # (B, h, Q, L)
        scale = 1.0 / (1.0 - p)
    return _FusedAttention.apply(qkv, allowed, keep, scale, queries, n_head)


def attention(qkv: torch.Tensor, attend: torch.Tensor, queries: int, n_head: int, p: float,
              training: bool) -> torch.Tensor:
    """The attention of the last ``queries`` positions (see ``attention_torch``), fused where it can be."""
    if qkv.shape[1] <= MAX_TOKENS and qkv.shape[2] // 3 <= MAX_WIDTH and fused_available(qkv):
        return attention_fused(qkv, attend, queries, n_head, p, training)
    return attention_torch(qkv, attend, queries, n_head, p, training)
