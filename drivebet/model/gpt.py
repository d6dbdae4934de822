"""A small causal transformer (nanoGPT-style) over observation tokens and an action query.

For speed on CPU, with the same maths as the textbook version: the attention runs in one C
pass each way where it can (``drivebet.model.attention``), dropout uses the cheaper samplers of
``drivebet.model.dropout``, and ``MiniGPT(..., last_only=True)`` runs the final block for the
last token only (a caller that reads only the action query's output needs no other output of
the last block).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from drivebet.model.attention import attention
from drivebet.model.config import GPTConfig
from drivebet.model.dropout import Dropout


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: GPTConfig):
        super().__init__()
        self.n_head = cfg.n_head
        self.dropout = cfg.dropout
        self.qkv = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)
        self.proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.resid_drop = Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, attend: torch.Tensor, queries: int) -> torch.Tensor:
        """x (B, L, D); attend (B, 1, L, L) bool, True where query i may read key j -> the outputs
        of the last ``queries`` positions, (B, queries, D)."""
        y = attention(self.qkv(x), attend, queries, self.n_head, self.dropout, self.training)
        return self.resid_drop(self.proj(y))


class MLP(nn.Module):
    def __init__(self, cfg: GPTConfig):
        super().__init__()
        self.fc = nn.Linear(cfg.n_embd, 4 * cfg.n_embd)
        self.proj = nn.Linear(4 * cfg.n_embd, cfg.n_embd)
        self.drop = Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.proj(F.gelu(self.fc(x))))


class Block(nn.Module):
    def __init__(self, cfg: GPTConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.n_embd)
        self.attn = CausalSelfAttention(cfg)
        self.ln2 = nn.LayerNorm(cfg.n_embd)
        self.mlp = MLP(cfg)

    def forward(self, x: torch.Tensor, attend: torch.Tensor, queries: int | None = None) -> torch.Tensor:
        """x (B, L, D) -> (B, Q, D): the block's output at the last ``queries`` positions (all if None)."""
        q = x.shape[1] if queries is None else queries
        x = x[:, x.shape[1] - q:] + self.attn(self.ln1(x), attend, q)
        return x + self.mlp(self.ln2(x))


class MiniGPT(nn.Module):
    """Pre-norm transformer; token i attends to present tokens j <= i."""

    def __init__(self, cfg: GPTConfig):
        super().__init__()
        self.drop = Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(cfg.n_embd)
        self.apply(_init_weights)

    def forward(self, x: torch.Tensor, present: torch.Tensor | None = None, last_only: bool = False) -> torch.Tensor:
        """x (B, L, D) token embeddings, present (B, L) bool (absent keys are never read) -> (B, L, D),
        or (B, 1, D) for the last token alone when ``last_only``.

        Every query must see at least one present key: keep token 0 present.
        """
        b, n, _ = x.shape
        attend = torch.ones(n, n, dtype=torch.bool, device=x.device).tril()[None, None]         # (1, 1, L, L) causal
        if present is not None:
            attend = attend & present[:, None, None, :]                        # (B, 1, L, L)
        x = self.drop(x)
        for i, block in enumerate(self.blocks):
            x = block(x, attend, 1 if last_only and i == len(self.blocks) - 1 else None)
        return self.ln_f(x)


def _init_weights(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, std=0.02)
        nn.init.zeros_(m.bias)


def query_output(gpt: MiniGPT, tokens: torch.Tensor, present: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """The GPT output at a learned action-query token (1, 1, D) appended after the observation tokens (B, L, D)
    with their presence (B, L) -> (B, D): the causal trunk's reading of the observation (VQ-BeT, BeT)."""
    b = tokens.shape[0]
    x = torch.cat([tokens, query.expand(b, -1, -1)], dim=1)                   # (B, L+1, D)
    present = torch.cat([present, torch.ones(b, 1, dtype=torch.bool, device=x.device)], dim=1)
    return gpt(x, present, last_only=True)[:, 0]
