"""ARBeT: an autoregressive next-token planner over directional-step tokens (``tokenizer``).

Before training, BPE merges are learned on the train split's plans (in metres: the model keeps
the target normalisation as buffers, with the merges, so a loaded run needs nothing else).
A causal transformer reads [BOS, token_1, ...] and predicts the next token; the observation
conditions every block through adaptive layer norm (observation only, no past actions).
Loss: cross-entropy over the plan's tokens and its EOS (padding ignored).

Planning samples from BOS, one token per pass (the prefix's keys and values cached), at temperature
``arbet.temperature`` times plan's ``temperature`` (0.7 at plan's default 1.0), over the top_k
tokens; greedy takes the argmax. PAD, BOS, EOS and unlearned merge slots are never drawn, and a
plan ends at its T-th waypoint MARK (or after ``max_tokens``, the rest continued at constant
velocity by the decoder). Yaw comes from the decoded waypoints (``tokenizer.headings``).
``probs`` is the model's probability (temperature 1) of the drawn string up to its last mark.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from drivebet.model.adaln import AdaLNTransformer, ObservationVector
from drivebet.model.config import CHANNELS
from drivebet.model.heads import sample_logits
from drivebet.model.tokenizer import BASE_VOCAB, BOS, EOS, PAD, StepTokenizer, headings

if TYPE_CHECKING:
    from drivebet.model.arbet.config import ARBeTRunConfig


class ARBeT(nn.Module):
    """Token embedding + learned positions -> causal adaLN transformer -> next-token logits."""

    def __init__(self, cfg: ARBeTRunConfig, dims: dict[str, int]):
        super().__init__()
        c = self.cfg = cfg.arbet
        d = c.trunk.n_embd
        self.horizon = dims["horizon"]
        self.vocab = BASE_VOCAB + c.merges
        self.register_buffer("merges", torch.full((c.merges, 2), -1, dtype=torch.long))   # learned by fit_data
        self.register_buffer("target_mean", torch.zeros(self.horizon, CHANNELS))
        self.register_buffer("target_std", torch.ones(self.horizon, CHANNELS))
        self.obs = ObservationVector(dims, d, cfg.encoder)
        self.embed = nn.Embedding(self.vocab, d)
        self.pos = nn.Parameter(torch.zeros(1, c.max_tokens, d))
        nn.init.normal_(self.pos, std=0.02)
        self.net = AdaLNTransformer(c.trunk, self.vocab)
        self._tok: tuple[torch.Tensor, StepTokenizer] | None = None

    def policy_parameters(self) -> list[nn.Parameter]:
        """Every parameter (the merges and normalisation are buffers, set by ``fit_data``)."""
        return list(self.parameters())

    @property
    def tokenizer(self) -> StepTokenizer:
        """The tokenizer of the current ``merges`` buffer (rebuilt when it changes, e.g. on load)."""
        if self._tok is None or not torch.equal(self._tok[0], self.merges):
            self._tok = (self.merges.clone(), StepTokenizer(self.cfg.cell, self.merges.cpu().numpy()))
        return self._tok[1]

    @torch.no_grad()
    def fit_data(self, target: torch.Tensor, mask: torch.Tensor, target_mean: torch.Tensor,
                 target_std: torch.Tensor, seed: int) -> None:
        """Learn the BPE merges on the whole train split (normalised target (N, T, 3), mask (N, T))."""
        self.target_mean.copy_(target_mean)
        self.target_std.copy_(target_std)
        tok = StepTokenizer.fit(self._metres(target)[..., :2], mask.cpu().numpy(), self.cfg.cell, self.cfg.merges)
        self.merges.copy_(torch.from_numpy(tok.merges_table(self.cfg.merges)).to(self.merges.device))

    def _metres(self, target: torch.Tensor) -> np.ndarray:
        return (target * self.target_std + self.target_mean).cpu().numpy()

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised observation -> the (B, D) vector that conditions every block."""
        return self.obs(obs)

    def logits(self, obs: dict[str, torch.Tensor], inputs: torch.Tensor) -> torch.Tensor:
        """inputs (B, L) token ids starting with BOS -> next-token logits (B, L, V)."""
        n = inputs.shape[1]
        x = self.embed(inputs) + self.pos[:, :n]
        return self.net(x, self.encode(obs), causal=True)

    def policy_loss(self, obs: dict[str, torch.Tensor], target: torch.Tensor,
                    mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Cross-entropy of each next token of the target's string (padding ignored)."""
        ids, _ = self.tokenizer.encode(self._metres(target)[..., :2], mask.cpu().numpy(), self.cfg.max_tokens)
        tokens = torch.from_numpy(ids).to(target.device)
        width = int((tokens != PAD).sum(1).max())                              # trim the batch's padding
        tokens = tokens[:, :width]
        inputs = torch.cat([torch.full_like(tokens[:, :1], BOS), tokens[:, :-1]], dim=1)
        logits = self.logits(obs, inputs)
        loss = F.cross_entropy(logits.flatten(0, 1), tokens.flatten(), ignore_index=PAD)
        return loss, {"token_loss": loss}

    def plan(self, obs: dict[str, torch.Tensor], num_samples: int, greedy: bool, temperature: float,
             top_k: int | None, generator: torch.Generator | None) -> tuple[torch.Tensor, None, torch.Tensor]:
        """-> normalised chunks (B, S, T, 3), no codes, string probabilities (B, S)."""
        obs_s = {k: v.repeat_interleave(num_samples, 0) for k, v in obs.items()}
        n = obs_s["ego_state"].shape[0]
        tok = self.tokenizer
        dev = self.pos.device
        banned = torch.zeros(self.vocab, dtype=torch.bool, device=dev)
        banned[[PAD, BOS, EOS]] = True
        banned[BASE_VOCAB + len(tok.merges):] = True                           # merge slots never learned
        is_mark = torch.from_numpy(tok.mark).to(dev)
        seq = torch.full((n, 1), BOS, dtype=torch.long, device=dev)
        marks = torch.zeros(n, dtype=torch.long, device=dev)
        prob = torch.ones(n, device=dev)
        cond = self.encode(obs_s)                                              # (N, D)
        caches: list[list[torch.Tensor]] = [[] for _ in self.net.blocks]       # keys / values of the prefix
        for i in range(self.cfg.max_tokens):
            x = self.embed(seq[:, -1:]) + self.pos[:, i:i + 1]                 # the newest token only
            logits = self.net(x, cond, causal=True, caches=caches)[:, -1].masked_fill(banned, float("-inf"))
            pick = sample_logits(logits, greedy, temperature * self.cfg.temperature, top_k, generator)
            live = marks < self.horizon
            prob = torch.where(live, prob * logits.softmax(-1).gather(1, pick[:, None])[:, 0], prob)
            pick = torch.where(live, pick, torch.full_like(pick, EOS))        # finished strings only pad on
            marks = marks + (live & is_mark[pick]).long()
            seq = torch.cat([seq, pick[:, None]], dim=1)
            if bool((marks >= self.horizon).all()):
                break
        xy, _ = tok.decode(seq[:, 1:].cpu().numpy(), self.horizon)                   # (N, T, 2) m
        plan = np.concatenate([xy, headings(xy)[..., None]], axis=-1)
        chunk = (torch.from_numpy(plan).float().to(dev) - self.target_mean) / self.target_std
        b = n // num_samples
        return chunk.view(b, num_samples, self.horizon, CHANNELS), None, prob.view(b, num_samples)

