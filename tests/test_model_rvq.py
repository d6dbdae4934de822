"""Residual VQ-VAE: learns a multimodal chunk set, uses its codes, and each stage refines the last."""

import math

import pytest
import torch

from drivebet.model.config import RVQConfig
from drivebet.model.rvq import RVQVAE, ResidualQuantizer


def _toy_chunks(n: int, seed: int) -> torch.Tensor:
    """(n, 12, 3) normalised-scale chunks: 3 lateral manoeuvres x a continuum of speeds."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.5, 6.0, 12)
    mode = torch.randint(0, 3, (n,), generator=g).float() - 1.0            # -1 right, 0 keep, 1 left
    speed = torch.rand(n, generator=g) * 2.0 - 1.0
    x = speed[:, None] * t / 3.0
    s = (t / 5.0).clamp(max=1.0)
    y = mode[:, None] * (3 * s ** 2 - 2 * s ** 3)
    yaw = mode[:, None] * 0.3 * torch.sin(math.pi * s)
    return torch.stack([x, y, yaw], dim=-1) + 0.01 * torch.randn(n, 12, 3, generator=g)


def _train_rvq(steps: int) -> tuple[RVQVAE, list[float], torch.Tensor]:
    torch.manual_seed(0)
    data = _toy_chunks(2048, 1)
    mask = torch.ones(2048, 12, dtype=torch.bool)
    cfg = RVQConfig(num_quantizers=2, codebook_size=16, latent_dim=8, hidden=64, layers=1)
    vae = RVQVAE(12, 3, cfg)
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    errors = []
    for _ in range(steps):
        idx = torch.randint(0, 2048, (256,))
        out = vae(data[idx], mask[idx])
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        errors.append(float(out["recon_loss"].detach()))
    return vae.eval(), errors, data


@pytest.fixture(scope="module")
def trained():
    return _train_rvq(300)


def test_rvq_reconstruction_error_falls_and_most_codes_are_used(trained):
    vae, errors, data = trained
    assert sum(errors[-20:]) / 20 < 0.3 * sum(errors[:5]) / 5
    codes = vae.codes(data, torch.ones(len(data), 12, dtype=torch.bool))     # (N, 2)
    for layer in range(2):
        used = torch.unique(codes[:, layer]).numel()
        assert used > 8, f"codebook {layer} uses only {used} of 16 codes"


def test_second_residual_stage_lowers_reconstruction_error(trained):
    vae, _, data = trained
    mask = torch.ones(len(data), 12, dtype=torch.bool)
    codes = vae.codes(data, mask)
    with torch.no_grad():
        err1 = (vae.decode_codes(codes, layers=1) - data).pow(2).mean()
        err2 = (vae.decode_codes(codes, layers=2) - data).pow(2).mean()
    assert err2 < 0.8 * err1


def test_dead_code_is_moved_onto_recent_encoder_outputs():
    torch.manual_seed(0)
    q = ResidualQuantizer(RVQConfig(num_quantizers=1, codebook_size=4, latent_dim=2, dead_code_threshold=0.5))
    z = torch.randn(64, 2)
    q.train()
    q(z)                                                                   # data-dependent initialisation
    q.codebooks[0, 3] = torch.tensor([100.0, 100.0])                       # a code no vector will choose
    q.embed_sum[0, 3] = q.codebooks[0, 3] * 0.6
    q.cluster_size[0, 3] = 0.6
    for _ in range(10):                                                    # EMA count decays below 0.5
        q(z)
    assert q.codebooks[0, 3].abs().max() < 10.0                            # now among the data
    assert float(q.cluster_size[0].min()) > 0.0


def test_quantised_latent_passes_gradient_straight_through_to_encoder():
    torch.manual_seed(0)
    vae = RVQVAE(12, 3, RVQConfig(latent_dim=4, hidden=16, layers=1))
    out = vae(_toy_chunks(32, 0), torch.ones(32, 12, dtype=torch.bool))
    out["recon_loss"].backward()
    assert vae.encoder[0].weight.grad.abs().sum() > 0
