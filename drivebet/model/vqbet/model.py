"""VQ-BeT: observation tokens + an action query through a causal GPT, then code and offset heads.

Training has two stages: the RVQ-VAE learns to tokenise future chunks (``stage1_loss``), is
frozen, and the rest learns to predict the tokens of the expert's chunk plus a continuous
offset (``policy_loss``). At inference the chosen codes are decoded and the offset added.
"""

from __future__ import annotations

import torch
from torch import nn

from drivebet.model.config import CHANNELS
from drivebet.model.encoders import ObservationEncoder
from drivebet.model.gpt import MiniGPT, query_output
from drivebet.model.heads import CodeHeads, draw_with_uniforms
from drivebet.model.rvq import RVQVAE
from drivebet.model.vqbet.config import VQBeTRunConfig


class VQBeT(nn.Module):
    """All parts of the planner; ``rvq`` is stage 1, everything else stage 2."""

    def __init__(self, cfg: VQBeTRunConfig, dims: dict[str, int]):
        super().__init__()
        d = cfg.gpt.n_embd
        self.rvq = RVQVAE(dims["horizon"], CHANNELS, cfg.rvq)
        self.encoder = ObservationEncoder(dims, d, cfg.encoder)
        self.query = nn.Parameter(torch.zeros(1, 1, d))
        nn.init.normal_(self.query, std=0.02)
        self.gpt = MiniGPT(cfg.gpt)
        self.heads = CodeHeads(d, dims["horizon"], CHANNELS, cfg.rvq, cfg.heads)

    def policy_parameters(self) -> list[nn.Parameter]:
        """Parameters trained in stage 2 (all but the RVQ-VAE)."""
        return [p for name, p in self.named_parameters() if not name.startswith("rvq.")]

    def stage1_parameters(self) -> list[nn.Parameter]:
        """Parameters trained in stage 1 (the RVQ-VAE's encoder and decoder; codebooks are EMA buffers)."""
        return list(self.rvq.parameters())

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised observation -> the GPT output at the action-query token, (B, D)."""
        tokens, present = self.encoder(obs)                                    # (B, L, D), (B, L)
        return query_output(self.gpt, tokens, present, self.query)

    def stage1_loss(self, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Stage 1: target (B, T, 3) normalised, mask (B, T) -> the RVQ-VAE's loss and logged terms."""
        out = self.rvq(target, mask)
        logs = {"recon_loss": out["recon_loss"], "commit_loss": out["commit_loss"]}
        for i in range(out["usage"].shape[0]):
            logs[f"usage{i}"] = out["usage"][i]
            logs[f"perplexity{i}"] = out["perplexity"][i]
            logs[f"dead{i}"] = out["dead"][i]
        return out["loss"], logs

    def stage1_reconstruction(self, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The RVQ-VAE's reconstruction (B, T, 3) of target (B, T, 3) normalised, mask (B, T)."""
        return self.rvq(target, mask)["recon"]

    def freeze_stage1(self) -> None:
        """The RVQ-VAE in eval mode (no EMA codebook updates) and without gradients."""
        self.rvq.eval()
        self.rvq.requires_grad_(False)

    @torch.no_grad()
    def policy_targets(self, target: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """What ``policy_loss`` needs of the frozen RVQ-VAE per sample: the codes of target (N, T, 3)
        normalised, mask (N, T), as ``codes`` (N, Nq), and their decoded chunk ``decoded`` (N, T, 3).

        In full precision even under bf16 autocast: a near-tie between codes must resolve as it
        does in stage 1. A pure function of each sample and the frozen RVQ-VAE, so the trainer
        computes it once per train sample when stage 2 starts.
        """
        with torch.autocast(target.device.type, enabled=False):
            codes = self.rvq.codes(target, mask)                               # (N, Nq)
            return {"codes": codes, "decoded": self.rvq.decode_codes(codes)}  # decoded (N, T, 3)

    def policy_loss(self, obs: dict[str, torch.Tensor], target: torch.Tensor, mask: torch.Tensor,
                    targets: dict[str, torch.Tensor] | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Stage 2: focal losses on the target's codes + L1 of decoded chunk + offset vs target.
        ``targets``: this batch's ``policy_targets(target, mask)`` when computed beforehand."""
        t = self.policy_targets(target, mask) if targets is None else targets
        return self.heads.loss(self.encode(obs), t["codes"], t["decoded"], target, mask)

    def plan(self, obs: dict[str, torch.Tensor], num_samples: int, greedy: bool, temperature: float,
             top_k: int | None, generator: torch.Generator | None,
             primary_bias: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> normalised chunks (B, S, T, 3), codes (B, S, Nq), probabilities (B, S); one GPT pass.
        ``primary_bias`` (B, K): added to the primary code logits before choosing (hysteresis)."""
        h = self.encode(obs)                                           # (B, D)
        b = h.shape[0]
        codes, prob = self.heads.sample(h, num_samples, greedy, temperature, top_k, generator, primary_bias)
        chunk = self.rvq.decode_codes(codes) + self.heads.offsets(h.repeat_interleave(num_samples, 0), codes)
        return chunk.view(b, num_samples, *chunk.shape[1:]), codes.view(b, num_samples, -1), prob.view(b, num_samples)

    def export_controls(self) -> dict[str, tuple[int, ...]]:
        """The inputs besides the observation ``traced_plan`` takes, each with its trailing shape (after
        (B, S) for ``uniform``, (B,) for ``primary_bias``; scalars: ())."""
        k, nq = self.heads.k, self.heads.nq
        return {"uniform": (nq,), "temperature": (), "top_k": (), "greedy": (), "primary_bias": (k,)}

    def traced_plan(self, obs: dict[str, torch.Tensor], uniform: torch.Tensor, temperature: torch.Tensor,
                    top_k: torch.Tensor, greedy: torch.Tensor, primary_bias: torch.Tensor) -> dict[str, torch.Tensor]:
        """``plan`` with its randomness given, in operators an ONNX graph has (``drivebet.export``): uniform
        (B, S, Nq) in [0, 1) draws the S samples' codes (``draw_with_uniforms``), temperature () float,
        top_k () int64 in 1..K, greedy () bool, primary_bias (B, K). -> chunks (B, S, T, 3) normalised,
        codes (B, S, Nq), probs (B, S), code_logits (B, S, Nq, K) (each layer's, given the codes before it)
        and offsets (B, S, T, 3), the offset head's part of the chunks."""
        h = self.encode(obs)                                           # (B, D)
        b, s, nq = uniform.shape
        hs = h[:, None].expand(-1, s, -1).reshape(b * s, -1)                   # (B*S, D)
        u = uniform.reshape(b * s, nq)
        bias = primary_bias[:, None].expand(-1, s, -1).reshape(b * s, -1)      # (B*S, K)
        codes, prob, logits = self.heads.select(
            hs, lambda choice, i: draw_with_uniforms(choice, u[:, i], temperature, top_k, greedy), bias)
        offsets = self.heads.offsets(hs, codes)                                # (B*S, T, 3)
        chunk = self.rvq.decode_codes(codes) + offsets
        return {"chunks": chunk.view(b, s, *chunk.shape[1:]), "codes": codes.view(b, s, nq),
                "probs": prob.view(b, s), "code_logits": logits.view(b, s, nq, -1),
                "offsets": offsets.view(b, s, *offsets.shape[1:])}
