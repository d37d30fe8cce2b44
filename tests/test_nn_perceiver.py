"""CausalObservationPerceiver: paper-size parameter count, shapes and the causal structure."""

from __future__ import annotations

import pytest
import torch

from cage.nn.perceiver import CausalObservationPerceiver

CAMERAS, STEPS, TOKENS, DIM = 2, 4, 3, 32


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_paper_configuration_count_and_shape():
    perceiver = CausalObservationPerceiver().eval()
    # latents 2,048 + input LayerNorm 1,024 + cross block + 4 self blocks, 4,201,472 each.
    assert count(perceiver) == 21_010_432 == 2_048 + 1_024 + 5 * 4_201_472
    with torch.no_grad():
        out = perceiver(torch.randn(2, 2, 4, 16, 512))  # (b, n_cam, t, l, d), fewer tokens than 256 for speed
    assert out.shape == (2, 4, 512)


@pytest.fixture
def perceiver() -> CausalObservationPerceiver:
    torch.manual_seed(0)
    return CausalObservationPerceiver(num_latents=STEPS, dim=DIM, num_layers=2, num_heads=4).eval()


@torch.no_grad()
@pytest.mark.parametrize("t", range(STEPS - 1))
def test_latent_t_ignores_every_camera_after_step_t(perceiver: CausalObservationPerceiver, t: int):
    tokens = torch.randn(2, CAMERAS, STEPS, TOKENS, DIM)
    reference = perceiver(tokens)
    future = tokens.clone()
    future[:, :, t + 1 :] = torch.randn_like(future[:, :, t + 1 :]) * 5.0  # every camera
    changed = perceiver(future)
    torch.testing.assert_close(changed[:, : t + 1], reference[:, : t + 1], atol=1e-6, rtol=0)
    assert not torch.allclose(changed[:, t + 1 :], reference[:, t + 1 :], atol=1e-3)


@torch.no_grad()
@pytest.mark.parametrize("camera", range(CAMERAS))
@pytest.mark.parametrize("s", range(STEPS))
def test_latent_t_sees_each_camera_at_steps_up_to_t(
    perceiver: CausalObservationPerceiver, camera: int, s: int
):
    tokens = torch.randn(2, CAMERAS, STEPS, TOKENS, DIM)
    reference = perceiver(tokens)
    past = tokens.clone()
    past[:, camera, s] += torch.randn_like(past[:, camera, s])
    changed = perceiver(past)
    # A change at step s moves every latent t >= s (so the causality test above can fail) ...
    for t in range(s, STEPS):
        assert (changed[:, t] - reference[:, t]).abs().max() > 1e-3
    # ... and none before it.
    torch.testing.assert_close(changed[:, :s], reference[:, :s], atol=1e-6, rtol=0)


def test_bad_arguments_raise_with_the_value():
    with pytest.raises(ValueError, match="num_latents=0"):
        CausalObservationPerceiver(num_latents=0)
    with pytest.raises(ValueError, match="num_heads=5"):
        CausalObservationPerceiver(dim=32, num_heads=5)
    perceiver = CausalObservationPerceiver(num_latents=STEPS, dim=DIM, num_layers=1, num_heads=4)
    with pytest.raises(ValueError, match=r"\(2, 2, 3, 3, 32\)"):
        perceiver(torch.randn(2, 2, 3, 3, DIM))  # T=3 steps for 4 latents
    with pytest.raises(ValueError, match="B, N_cam, T, L, D"):
        perceiver(torch.randn(2, STEPS, TOKENS, DIM))
