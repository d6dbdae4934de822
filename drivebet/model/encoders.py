"""Observation encoders: normalised ego + object-set features -> a sequence of D-wide tokens.

Token order: [ego, command?, lanes?, object_1 .. object_K | pooled objects]. Objects arrive
nearest first, so a learned per-position embedding also tells the model each object's rank.
The lane token (the lane centre points ahead, ``lanes_ahead``) exists, and the neighbour
features (gaps and closing speeds ahead / behind in the ego and adjacent lanes, ``neighbours``)
join the ego token's input, when the model's ``dims`` name them (``lane_points``,
``neighbour_slots``: trained on samples that hold those arrays); a run trained without them has
neither and never reads those arrays. The neighbours go into the ego token rather than a token
of their own: the leader's gap then sits beside the ego's speed, and the sequence stays short
(a token costs every attention layer; on the demo samples two extra tokens made VQ-BeT's stage 2
about 25 % slower per step, one about 9 %).
"""

from __future__ import annotations

import torch
from torch import nn

from drivebet.model.config import EncoderConfig
from drivebet.model.dropout import Dropout
from drivebet.model.pool import masked_max_pool, pool_available


def mlp(sizes: list[int], dropout: float = 0.0) -> nn.Sequential:
    """Linear layers of the given widths with GELU (and dropout) between them, none after the last."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.GELU())
            if dropout > 0.0:
                layers.append(Dropout(dropout))
    return nn.Sequential(*layers)


class EgoEncoder(nn.Module):
    """Ego state + masked, flattened history (+ ``extra`` more inputs, e.g. the neighbours) -> one token."""

    def __init__(self, ego_features: int, history: int, history_features: int, dim: int, cfg: EncoderConfig,
                 extra: int = 0):
        super().__init__()
        self.net = mlp([ego_features + history * (history_features + 1) + extra, cfg.hidden, dim], cfg.dropout)

    def forward(self, ego_state: torch.Tensor, history: torch.Tensor, history_mask: torch.Tensor,
                extra: torch.Tensor | None = None) -> torch.Tensor:
        """ego_state (B, Fe), history (B, H, Fh) with absent steps zeroed, history_mask (B, H), extra (B, E)
        or None -> (B, D)."""
        b = ego_state.shape[0]
        parts = [ego_state, history.reshape(b, -1), history_mask.float()] + ([] if extra is None else [extra])
        return self.net(torch.cat(parts, dim=-1))                                  # (B, Fe + H*(Fh+1) + E)


def flat_masked(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """A fixed-layout masked array (B, *slots, F), zero where masked, and its mask (B, *slots) ->
    (B, slots * (F + 1)): the values then the mask, flattened."""
    b = x.shape[0]
    return torch.cat([x.reshape(b, -1), mask.reshape(b, -1).float()], dim=-1)


class LaneEncoder(nn.Module):
    """Lane centre points ahead (B, R, P, 2) with their mask (B, R, P) -> one token (an MLP over
    ``flat_masked``)."""

    def __init__(self, rows: int, points: int, dim: int, cfg: EncoderConfig):
        super().__init__()
        self.net = mlp([rows * points * 3, cfg.hidden, dim], cfg.dropout)

    def forward(self, points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """points normalised, zero where masked -> (B, 1, D)."""
        return self.net(flat_masked(points, mask))[:, None]


class ObjectSetEncoder(nn.Module):
    """A shared per-object MLP; absent objects give zero tokens (and are masked out of attention)."""

    def __init__(self, object_features: int, dim: int, cfg: EncoderConfig):
        super().__init__()
        self.pooled = cfg.objects == "pooled"
        self.net = mlp([object_features, cfg.hidden, dim], cfg.dropout)

    def forward(self, objects: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """objects (B, K, Fo), mask (B, K) -> (B, K, D) tokens, or (B, 1, D) when pooled."""
        tok = self.net(objects)                                                       # (B, K, D)
        if not self.pooled:
            return tok * mask[..., None]
        if pool_available(tok):
            return masked_max_pool(tok, mask)                                         # the same, in C
        # masked max: an absent slot must never win (-inf added; the add passes gradients through
        # unchanged), and a scene with no objects pools to zeros. max with indices: its backward
        # scatters into the winning slot (a tie goes to one slot, not shared as amax's would)
        absent = torch.zeros(mask.shape + (1,), dtype=tok.dtype, device=tok.device).masked_fill_(
            ~mask[..., None], float("-inf"))                                          # (B, K, 1)
        filled = (tok + absent).max(dim=1, keepdim=True).values                       # (B, 1, D)
        return torch.where(mask.any(dim=1)[:, None, None], filled, torch.zeros_like(filled))


class ObservationEncoder(nn.Module):
    """All observation tokens with position embeddings, and which of them are present."""

    def __init__(self, dims: dict[str, int], dim: int, cfg: EncoderConfig):
        super().__init__()
        self.cfg = cfg
        self.neighbours = "neighbour_slots" in dims
        extra = dims["neighbour_slots"] * (dims["neighbour_features"] + 1) if self.neighbours else 0
        self.ego = EgoEncoder(dims["ego_features"], dims["history"], dims["history_features"], dim, cfg, extra)
        self.objects = ObjectSetEncoder(dims["object_features"], dim, cfg)
        self.command = nn.Embedding(len(cfg.commands), dim) if cfg.use_command else None   # ids: COMMAND_NAMES
        self.lanes = LaneEncoder(dims["lane_rows"], dims["lane_points"], dim, cfg) if "lane_points" in dims else None
        self.num_object_tokens = 1 if cfg.objects == "pooled" else dims["objects"]
        self.num_tokens = 1 + int(cfg.use_command) + int(self.lanes is not None) + self.num_object_tokens
        self.pos = nn.Parameter(torch.zeros(self.num_tokens, dim))
        nn.init.normal_(self.pos, std=0.02)

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised observation -> tokens (B, L, D) and present (B, L) bool."""
        extra = flat_masked(obs["neighbours"], obs["neighbours_mask"]) if self.neighbours else None
        ego = self.ego(obs["ego_state"], obs["ego_history"], obs["ego_history_mask"], extra)[:, None]  # (B, 1, D)
        b = ego.shape[0]
        tokens = [ego]
        present = [torch.ones(b, 1, dtype=torch.bool, device=ego.device)]
        if self.command is not None:
            tokens.append(self.command(obs["command"])[:, None])                          # (B, 1, D)
            present.append(torch.ones(b, 1, dtype=torch.bool, device=ego.device))
        if self.lanes is not None:
            tokens.append(self.lanes(obs["lanes_ahead"], obs["lanes_ahead_mask"]))            # (B, 1, D)
            present.append(torch.ones(b, 1, dtype=torch.bool, device=ego.device))
        tokens.append(self.objects(obs["objects"], obs["objects_mask"]))
        if self.cfg.objects == "pooled":
            present.append(torch.ones(b, 1, dtype=torch.bool, device=ego.device))
        else:
            present.append(obs["objects_mask"])
        return torch.cat(tokens, dim=1) + self.pos, torch.cat(present, dim=1)
