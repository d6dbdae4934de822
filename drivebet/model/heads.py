"""VQ-BeT heads on the action-query output: code logits (focal loss) and the chunk offset (L1)."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from drivebet.model.config import HeadConfig, RVQConfig
from drivebet.model.encoders import mlp
from drivebet.model.rvq import masked_mean


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float) -> torch.Tensor:
    """Mean over N of -(1 - p_t)^gamma * log p_t; logits (N, K), target (N,) class index."""
    logp_t = F.log_softmax(logits.float(), dim=-1).gather(1, target[:, None])[:, 0]   # (N,), fp32 under autocast
    return (-(1.0 - logp_t.exp()).pow(gamma) * logp_t).mean()


class CodeHeads(nn.Module):
    """One logit head per codebook layer, plus an offset head conditioned on the chosen codes."""

    def __init__(self, dim: int, horizon: int, channels: int, rvq: RVQConfig, cfg: HeadConfig):
        super().__init__()
        self.cfg = cfg
        self.nq, self.k = rvq.num_quantizers, rvq.codebook_size
        self.horizon, self.channels = horizon, channels
        self.code_embed = nn.ModuleList(nn.Embedding(self.k, dim) for _ in range(self.nq))
        self.logit_heads = nn.ModuleList(
            mlp([dim * (2 if i > 0 and cfg.sequential else 1), cfg.hidden, self.k]) for i in range(self.nq))
        self.offset_head = mlp([2 * dim, cfg.hidden, cfg.hidden, horizon * channels]) if cfg.offset else None

    def _embed(self, codes: torch.Tensor, layers: int) -> torch.Tensor:
        """codes (N, Nq) -> sum of the embeddings of the first ``layers`` codes, (N, D)."""
        return sum(self.code_embed[j](codes[:, j]) for j in range(layers))

    def code_logits(self, h: torch.Tensor, layer: int, codes: torch.Tensor) -> torch.Tensor:
        """h (N, D), codes (N, Nq) of which only layers < ``layer`` are read -> logits (N, K)."""
        if layer > 0 and self.cfg.sequential:
            h = torch.cat([h, self._embed(codes, layer)], dim=-1)              # (N, 2D)
        return self.logit_heads[layer](h)

    def offsets(self, h: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """h (N, D), codes (N, Nq) -> correction (N, T, C) added to the decoded chunk (zeros without the head)."""
        if self.offset_head is None:
            return h.new_zeros(h.shape[0], self.horizon, self.channels)
        x = torch.cat([h, self._embed(codes, self.nq)], dim=-1)                # (N, 2D)
        return self.offset_head(x).view(-1, self.horizon, self.channels)

    def loss(self, h: torch.Tensor, codes: torch.Tensor, decoded: torch.Tensor, target: torch.Tensor,
             mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Teacher-forced losses given the target's codes (N, Nq) and their decoded chunk (N, T, C)."""
        logs: dict[str, torch.Tensor] = {}
        total = torch.zeros((), device=h.device)
        for i in range(self.nq):
            focal = focal_loss(self.code_logits(h, i, codes), codes[:, i], self.cfg.focal_gamma)
            weight = self.cfg.primary_weight if i == 0 else self.cfg.secondary_weight
            total = total + weight * focal
            logs[f"code{i}_loss"] = focal
        offset = masked_mean((decoded + self.offsets(h, codes) - target).abs(), mask)
        logs["offset_loss"] = offset
        if self.offset_head is None:                                           # logged, not trained
            return total, logs
        return total + self.cfg.offset_weight * offset, logs

    def sample(self, h: torch.Tensor, num_samples: int, greedy: bool, temperature: float,
               top_k: int | None, generator: torch.Generator | None,
               primary_bias: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """h (B, D) -> codes (B*S, Nq) chosen layer by layer, and their probability (B*S,).

        Samples are drawn from softmax(logits / temperature) restricted to the top_k codes;
        the reported probability is the model's own (temperature 1, no top-k) of the tuple.
        ``primary_bias`` (B, K) is added to the primary logits before choosing (not to the
        reported probability): a closed-loop caller's hysteresis towards its previous code.
        """
        hs = h.repeat_interleave(num_samples, dim=0)                           # (B*S, D)
        bias = None if primary_bias is None else primary_bias.repeat_interleave(num_samples, dim=0)
        codes, prob, _ = self.select(
            hs, lambda choice, _: sample_logits(choice, greedy, temperature, top_k, generator), bias)
        return codes, prob

    def select(self, hs: torch.Tensor, choose: Callable[[torch.Tensor, int], torch.Tensor],
               primary_bias: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """hs (N, D) -> codes (N, Nq), their probability (N,) and each layer's logits (N, Nq, K), given
        the codes of the layers before it. ``choose(logits (N, K), layer) -> (N,)`` picks a layer's
        codes from its logits plus ``primary_bias`` (N, K) at layer 0; ``sample`` draws with torch's
        generator, the exported graph (``drivebet.export``) with ``draw_with_uniforms``."""
        codes = torch.zeros(hs.shape[0], self.nq, dtype=torch.long, device=hs.device)
        prob = torch.ones(hs.shape[0], device=hs.device)
        layers = []
        for i in range(self.nq):
            logits = self.code_logits(hs, i, codes)                            # (N, K)
            pick = choose(logits if i > 0 or primary_bias is None else logits + primary_bias, i)
            codes[:, i] = pick
            prob = prob * logits.softmax(dim=-1).gather(1, pick[:, None])[:, 0]
            layers.append(logits)
        return codes, prob, torch.stack(layers, dim=1)


def sample_logits(logits: torch.Tensor, greedy: bool, temperature: float, top_k: int | None,
                  generator: torch.Generator | None) -> torch.Tensor:
    """logits (N, K) -> one index per row (N,): the argmax, or a draw from softmax(logits /
    temperature) restricted to the top_k entries."""
    if greedy:
        return logits.argmax(-1)
    scaled = logits / temperature
    if top_k is not None and top_k < logits.shape[-1]:
        kth = scaled.topk(top_k, dim=-1).values[:, -1:]
        scaled = scaled.masked_fill(scaled < kth, float("-inf"))
    return torch.multinomial(scaled.softmax(-1), 1, generator=generator)[:, 0]


def draw_with_uniforms(logits: torch.Tensor, uniform: torch.Tensor, temperature: torch.Tensor,
                       top_k: torch.Tensor, greedy: torch.Tensor) -> torch.Tensor:
    """``sample_logits`` with the randomness given, in operators ONNX has (no Multinomial, whose sample
    count cannot be dynamic): logits (N, K), uniform (N,) in [0, 1), temperature () float, top_k ()
    int64 in 1..K, greedy () bool -> (N,) int64. A draw is the first code whose cumulative probability
    exceeds ``uniform`` (inverse CDF), so codes outside the top_k are never drawn."""
    scaled = logits / temperature
    kth = scaled.sort(dim=-1, descending=True).values.gather(1, (top_k - 1).reshape(1, 1).expand(logits.shape[0], 1))
    p = scaled.masked_fill(scaled < kth, float("-inf")).softmax(dim=-1)      # (N, K)
    cdf = p.cumsum(dim=-1)
    drawn = (cdf < uniform[:, None] * cdf[:, -1:]).sum(dim=-1).clamp_max(logits.shape[-1] - 1)
    return torch.where(greedy, logits.argmax(dim=-1), drawn)
