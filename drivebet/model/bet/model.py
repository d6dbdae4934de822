"""BeT: k-means bins over the training chunks, a categorical bin head and a per-bin offset head.

The method VQ-BeT replaced. Before training, k-means (k-means++ seeding, then Lloyd steps,
all seeded by ``train.seed``) clusters the normalised, flattened (T * 3) train chunks; the
centres are a buffer, saved with the weights. The same observation encoder and MiniGPT trunk
as VQ-BeT read the observation and an action query; from the query's output one head gives
bin logits (focal loss, as BeT, gamma ``bet.focal_gamma``) and one head a (T, 3) offset for
every bin, of which only the target's bin is trained (L1 of centre + offset vs the target).
Planning: a bin is drawn (or the argmax taken), its centre plus its offset is the plan.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from drivebet.model.config import CHANNELS
from drivebet.model.encoders import ObservationEncoder, mlp
from drivebet.model.gpt import MiniGPT, query_output
from drivebet.model.heads import draw_with_uniforms, focal_loss, sample_logits
from drivebet.model.rvq import masked_mean

if TYPE_CHECKING:
    from drivebet.model.bet.config import BeTRunConfig


def masked_sq_dist(x: torch.Tensor, w: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Squared distance over valid entries: x (N, F), weights w (N, F) of 0/1, centres (K, F) -> (N, K)."""
    return (w * x * x).sum(1, keepdim=True) - 2.0 * (w * x) @ centres.T + w @ (centres * centres).T


def kmeans(x: torch.Tensor, k: int, iters: int, generator: torch.Generator) -> torch.Tensor:
    """Centres (K, F) of the rows of x (N, F): k-means++ seeding, then ``iters`` Lloyd steps.

    Deterministic given the generator; a centre left empty keeps its position.
    """
    n = x.shape[0]
    centres = x[torch.randint(0, n, (1,), generator=generator)]
    d2 = (x - centres[0]).pow(2).sum(1)                                        # (N,) to the nearest centre
    for _ in range(1, k):
        pick = torch.multinomial(d2.clamp_min(0) + 1e-12, 1, generator=generator)
        centres = torch.cat([centres, x[pick]])
        d2 = torch.minimum(d2, (x - x[pick]).pow(2).sum(1))
    for _ in range(iters):
        assign = torch.cdist(x, centres).argmin(1)                            # (N,)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k).type_as(x)
        centres = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1.0)[:, None], centres)
    return centres


class BeT(nn.Module):
    """Observation tokens + action query through MiniGPT, then bin logits and per-bin offsets."""

    def __init__(self, cfg: BeTRunConfig, dims: dict[str, int]):
        super().__init__()
        self.cfg = cfg.bet
        d = cfg.gpt.n_embd
        self.horizon, self.k = dims["horizon"], cfg.bet.bins
        width = self.horizon * CHANNELS
        self.register_buffer("centres", torch.zeros(self.k, width))            # (K, T*3) normalised chunks
        self.encoder = ObservationEncoder(dims, d, cfg.encoder)
        self.query = nn.Parameter(torch.zeros(1, 1, d))
        nn.init.normal_(self.query, std=0.02)
        self.gpt = MiniGPT(cfg.gpt)
        self.bin_head = mlp([d, cfg.bet.hidden, self.k])
        self.offset_head = mlp([d, cfg.bet.hidden, cfg.bet.hidden, self.k * width])

    def policy_parameters(self) -> list[nn.Parameter]:
        """Every parameter (the bins are a buffer, fitted once by ``fit_data``)."""
        return list(self.parameters())

    @torch.no_grad()
    def fit_data(self, target: torch.Tensor, mask: torch.Tensor, target_mean: torch.Tensor,
                 target_std: torch.Tensor, seed: int) -> None:
        """k-means on up to ``bet.kmeans_samples`` fully valid normalised train chunks (N, T, 3), drawn with
        ``seed``; bins live in normalised units, so the target statistics are not needed."""
        full = target[mask.all(dim=1)].flatten(1)                              # (M, T*3)
        if full.shape[0] < self.k:
            full = (target * mask[..., None]).flatten(1)                      # too few complete chunks: use all
        g = torch.Generator().manual_seed(seed)
        if full.shape[0] > self.cfg.kmeans_samples:
            full = full[torch.randperm(full.shape[0], generator=g)[:self.cfg.kmeans_samples]]
        self.centres.copy_(kmeans(full, self.k, self.cfg.kmeans_iters, g))

    def assign(self, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The nearest bin (N,) of each chunk (N, T, 3), by the distance over its valid waypoints."""
        w = mask[..., None].expand_as(target).flatten(1).type_as(target)
        return masked_sq_dist(target.flatten(1), w, self.centres).argmin(1)

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised observation -> the GPT output at the action-query token, (B, D) (as VQ-BeT's trunk)."""
        tokens, present = self.encoder(obs)                                    # (B, L, D), (B, L)
        return query_output(self.gpt, tokens, present, self.query)

    def _chunks(self, h: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
        """h (N, D), bins (N,) -> centre + offset of those bins, (N, T, 3)."""
        off = self.offset_head(h).view(h.shape[0], self.k, -1)                 # (N, K, T*3)
        chunk = self.centres[bins] + off[torch.arange(h.shape[0], device=h.device), bins]
        return chunk.view(-1, self.horizon, CHANNELS)

    def policy_loss(self, obs: dict[str, torch.Tensor], target: torch.Tensor,
                    mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Focal loss on the target's bin + weighted L1 of that bin's centre + offset vs the target."""
        bins = self.assign(target, mask)
        h = self.encode(obs)
        focal = focal_loss(self.bin_head(h), bins, self.cfg.focal_gamma)
        offset = masked_mean((self._chunks(h, bins) - target).abs(), mask)
        return focal + self.cfg.offset_weight * offset, {"bin_loss": focal, "offset_loss": offset}

    def plan(self, obs: dict[str, torch.Tensor], num_samples: int, greedy: bool, temperature: float,
             top_k: int | None, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> normalised chunks (B, S, T, 3), bins (B, S, 1), bin probabilities (B, S); one GPT pass."""
        h = self.encode(obs)                                           # (B, D)
        b = h.shape[0]
        logits = self.bin_head(h).repeat_interleave(num_samples, 0)            # (B*S, K)
        bins = sample_logits(logits, greedy, temperature, top_k, generator)
        prob = logits.softmax(-1).gather(1, bins[:, None])[:, 0]
        chunk = self._chunks(h.repeat_interleave(num_samples, 0), bins)
        return chunk.view(b, num_samples, self.horizon, CHANNELS), bins.view(b, num_samples, 1), prob.view(b, num_samples)

    def export_controls(self) -> dict[str, tuple[int, ...]]:
        """The inputs besides the observation ``traced_plan`` takes (see ``VQBeT.export_controls``)."""
        return {"uniform": (1,), "temperature": (), "top_k": (), "greedy": ()}

    def traced_plan(self, obs: dict[str, torch.Tensor], uniform: torch.Tensor, temperature: torch.Tensor,
                    top_k: torch.Tensor, greedy: torch.Tensor) -> dict[str, torch.Tensor]:
        """``plan`` with its randomness given (uniform (B, S, 1) in [0, 1); see ``VQBeT.traced_plan``) ->
        chunks (B, S, T, 3) normalised, codes (B, S, 1) the bins, probs (B, S), code_logits (B, S, 1, K)."""
        h = self.encode(obs)                                           # (B, D)
        b, s, _ = uniform.shape
        hs = h[:, None].expand(-1, s, -1).reshape(b * s, -1)                   # (B*S, D)
        logits = self.bin_head(h)[:, None].expand(-1, s, -1).reshape(b * s, -1)  # (B*S, K)
        bins = draw_with_uniforms(logits, uniform.reshape(b * s), temperature, top_k, greedy)
        prob = logits.softmax(-1).gather(1, bins[:, None])[:, 0]
        return {"chunks": self._chunks(hs, bins).view(b, s, self.horizon, CHANNELS), "codes": bins.view(b, s, 1),
                "probs": prob.view(b, s), "code_logits": logits.view(b, s, 1, self.k)}
