"""Residual VQ-VAE over the whole normalised (T, 3) future chunk.

An MLP encodes the chunk to a latent z; Nq codebooks quantise it in turn, each the residual
the previous ones left; an MLP decodes the sum of the chosen code vectors. Codebooks are not
trained by gradient but by exponential moving averages of the vectors assigned to each code
(k-means in the limit); a code that stops being chosen is moved onto a recent encoder output
so that capacity is not wasted. Gradients reach the encoder through the straight-through
estimator plus the commitment loss.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from drivebet.model.config import RVQConfig
from drivebet.model.encoders import mlp


class ResidualQuantizer(nn.Module):
    """Nq EMA codebooks of K vectors of size Dz, applied to successive residuals."""

    def __init__(self, cfg: RVQConfig):
        super().__init__()
        self.cfg = cfg
        nq, k, dz = cfg.num_quantizers, cfg.codebook_size, cfg.latent_dim
        self.register_buffer("codebooks", torch.randn(nq, k, dz) * 0.1)       # (Nq, K, Dz)
        self.register_buffer("cluster_size", torch.zeros(nq, k))              # EMA of codes' batch counts
        self.register_buffer("embed_sum", torch.zeros(nq, k, dz))             # EMA of sums of assigned vectors
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))

    def nearest(self, r: torch.Tensor, layer: int) -> torch.Tensor:
        """r (N, Dz) -> index (N,) of the nearest code of ``layer``."""
        c = self.codebooks[layer]                                              # (K, Dz)
        d = r.pow(2).sum(1, keepdim=True) - 2 * r @ c.T + c.pow(2).sum(1)[None]  # (N, K)
        return d.argmin(dim=1)

    def lookup(self, codes: torch.Tensor, layers: int | None = None) -> torch.Tensor:
        """codes (N, Nq) -> sum of the first ``layers`` (default all) code vectors, (N, Dz)."""
        n = self.cfg.num_quantizers if layers is None else layers
        return sum(self.codebooks[i][codes[:, i]] for i in range(n))

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """z (N, Dz) -> quantised sum (N, Dz, no gradient), codes (N, Nq), per-layer usage statistics.

        In training mode each layer's codebook is updated from its residuals first (EMA, dead
        codes re-initialised); the assignment then uses the updated codebook.
        """
        z = z.detach()
        if self.training and not bool(self.initialised):
            self._initialise(z)
        residual = z
        quantised = torch.zeros_like(z)
        codes, usage, perplexity = [], [], []
        for i in range(self.cfg.num_quantizers):
            idx = self.nearest(residual, i)
            if self.training:
                self._ema_update(i, residual, idx)
                idx = self.nearest(residual, i)
            q = self.codebooks[i][idx]                                         # (N, Dz)
            counts = torch.bincount(idx, minlength=self.cfg.codebook_size).float()
            p = counts / counts.sum()
            usage.append((counts > 0).float().mean())
            perplexity.append(torch.exp(-(p * torch.log(p.clamp_min(1e-10))).sum()))
            codes.append(idx)
            quantised = quantised + q
            residual = residual - q
        stats = {
            "usage": torch.stack(usage),                                       # (Nq,) fraction of codes used
            "perplexity": torch.stack(perplexity),                             # (Nq,)
            "dead": (self.cluster_size < self.cfg.dead_code_threshold).sum(dim=1).float(),  # (Nq,)
        }
        return quantised, torch.stack(codes, dim=1), stats

    @torch.no_grad()
    def _initialise(self, z: torch.Tensor) -> None:
        # start every layer from data: layer i from residuals left by the freshly seeded layers < i
        residual = z
        for i in range(self.cfg.num_quantizers):
            pick = torch.randint(0, residual.shape[0], (self.cfg.codebook_size,))
            self.codebooks[i] = residual[pick]
            self.embed_sum[i] = residual[pick]
            self.cluster_size[i] = 1.0
            residual = residual - self.codebooks[i][self.nearest(residual, i)]
        self.initialised.fill_(True)

    @torch.no_grad()
    def _ema_update(self, layer: int, r: torch.Tensor, idx: torch.Tensor) -> None:
        decay, k = self.cfg.ema_decay, self.cfg.codebook_size
        onehot = F.one_hot(idx, k).type_as(r)                                  # (N, K)
        self.cluster_size[layer].mul_(decay).add_(onehot.sum(0), alpha=1 - decay)
        self.embed_sum[layer].mul_(decay).add_(onehot.T @ r, alpha=1 - decay)
        dead = self.cluster_size[layer] < self.cfg.dead_code_threshold
        n_dead = int(dead.sum())
        if n_dead:
            # move dead codes onto randomly chosen vectors of this batch (the most recent encoder outputs)
            pick = r[torch.randint(0, r.shape[0], (n_dead,))]
            self.embed_sum[layer][dead] = pick
            self.cluster_size[layer][dead] = 1.0
        n = self.cluster_size[layer].sum()
        eps = 1e-5
        smoothed = (self.cluster_size[layer] + eps) / (n + k * eps) * n        # Laplace smoothing keeps K > 0
        self.codebooks[layer] = self.embed_sum[layer] / smoothed[:, None]


class RVQVAE(nn.Module):
    """MLP encoder -> residual quantiser -> MLP decoder over a flattened (T, C) chunk."""

    def __init__(self, horizon: int, channels: int, cfg: RVQConfig):
        super().__init__()
        self.cfg = cfg
        self.horizon, self.channels = horizon, channels
        width = horizon * channels
        self.encoder = mlp([width] + [cfg.hidden] * cfg.layers + [cfg.latent_dim])
        self.quantizer = ResidualQuantizer(cfg)
        self.decoder = mlp([cfg.latent_dim] + [cfg.hidden] * cfg.layers + [width])

    def encode(self, chunk: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """chunk (N, T, C) normalised, mask (N, T) -> latent z (N, Dz); invalid steps are zeroed."""
        return self.encoder((chunk * mask[..., None]).flatten(1))

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """(N, Dz) -> (N, T, C)."""
        return self.decoder(latent).view(-1, self.horizon, self.channels)

    def decode_codes(self, codes: torch.Tensor, layers: int | None = None) -> torch.Tensor:
        """codes (N, Nq) -> decoded chunk (N, T, C) from the first ``layers`` codebooks (default all)."""
        return self.decode(self.quantizer.lookup(codes, layers))

    @torch.no_grad()
    def codes(self, chunk: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The code tuple (N, Nq) of each chunk, without touching the codebooks."""
        was = self.quantizer.training
        self.quantizer.eval()
        _, codes, _ = self.quantizer(self.encode(chunk, mask))
        self.quantizer.train(was)
        return codes

    def forward(self, chunk: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training pass: losses (scalars), reconstruction (N, T, C), codes (N, Nq), codebook stats."""
        z = self.encode(chunk, mask)                                           # (N, Dz)
        q, codes, stats = self.quantizer(z)
        z_q = z + (q - z).detach()                                             # straight-through
        recon = self.decode(z_q)                                               # (N, T, C)
        recon_loss = masked_mean((recon - chunk).pow(2), mask)
        commit_loss = F.mse_loss(z, q)
        return {
            "loss": recon_loss + self.cfg.commitment * commit_loss,
            "recon_loss": recon_loss,
            "commit_loss": commit_loss,
            "recon": recon,
            "codes": codes,
            **stats,
        }


def masked_mean(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of err (N, T, C) over the valid steps of mask (N, T); 0 when nothing is valid."""
    m = mask[..., None].type_as(err).expand_as(err)
    return (err * m).sum() / m.sum().clamp_min(1.0)
