"""What the diffusion loss trains is what the sampler undoes, on real data-module windows.

A policy whose noise prediction is exact (computed from the demonstrated chunk) must have zero loss and
must sample the demonstrated chunk back, decoded to the robot frame. A mismatch between the training noise
and the sampler (schedule, timesteps, prediction type, clipping of out-of-range targets, codec frames)
fails here exactly, where a trained model would only look a little worse.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cage import constants as K
from cage.data.datamodule import DemoDataModule
from cage.policies import CAGE
from tests.test_policy_cage import tiny_cage


class ExactNoiseCAGE(CAGE):
    """CAGE whose noise prediction is the true noise of the batch's demonstrated actions."""

    def predict_noise(self, noisy_actions, timesteps, cond, batch):
        alpha_bar = self.noise_scheduler.alphas_cumprod.to(noisy_actions.device)[timesteps].view(-1, 1, 1)
        return (noisy_actions - alpha_bar.sqrt() * batch[K.ACTION]) / (1 - alpha_bar).sqrt()


@pytest.mark.parametrize("representation", ["relative", "absolute"])
def test_exact_noise_prediction_has_zero_loss_and_samples_the_demonstration(
    synthetic_shards: Path, representation: str
) -> None:
    torch.manual_seed(0)
    policy = tiny_cage(ExactNoiseCAGE, action_representation=representation, num_inference_steps=10)
    datamodule = DemoDataModule(
        str(synthetic_shards),
        batch_size=20,
        num_workers=0,
        val_episodes=0,
        color_jitter=False,
        spec=policy.data_spec,
    )
    datamodule.setup("fit")
    bounds = datamodule.action_codec.bounds()
    policy.action_codec.set_bounds(bounds["workspace_low"], bounds["workspace_high"], bounds["width_max"])
    policy.eval()
    for batch in datamodule.train_dataloader():
        # Every normalized target is reachable: DDIM clips its clean-sample estimates to [-1, 1].
        assert batch[K.ACTION].abs().max() <= 1.0 + 1e-6
        assert float(policy.compute_loss(batch)) < 1e-8
        sampled = policy.sample_actions(batch)
        torch.testing.assert_close(sampled, batch[K.ACTION], atol=1e-5, rtol=0)
        errors = policy.action_errors(sampled, batch)
        assert errors["xyz_error_m"].shape == (batch[K.ACTION].shape[0],)  # per sample
        assert errors["xyz_error_m"].max() < 1e-5 and errors["width_error_m"].max() < 1e-5


def test_the_sampling_scheduler_is_built_once_and_leaves_training_untouched(monkeypatch) -> None:
    from diffusers import DDIMScheduler

    from tests.test_policy_cage import batch_for

    policy = tiny_cage().eval()
    batch = batch_for(policy)
    training_timesteps = policy.noise_scheduler.timesteps.clone()

    def built_again(*args, **kwargs):
        raise AssertionError("sample_actions built a scheduler")

    monkeypatch.setattr(DDIMScheduler, "from_config", built_again)
    torch.manual_seed(0)
    first = policy.sample_actions(batch)
    torch.manual_seed(0)
    torch.testing.assert_close(policy.sample_actions(batch), first)  # the same noise, the same chunk
    assert len(policy.sampling_scheduler.timesteps) == policy.num_inference_steps
    policy.sample_actions(batch, num_inference_steps=2)
    assert len(policy.sampling_scheduler.timesteps) == 2
    torch.testing.assert_close(policy.noise_scheduler.timesteps, training_timesteps)
