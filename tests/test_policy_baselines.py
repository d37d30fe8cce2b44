"""DP, RISE-lite and CAGE's ablated pieces: what they read, what trains, robot-frame predictions."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from einops import rearrange

from cage import constants as K
from cage.data.actions import change_frame, invert_pose, matrix_to_pose10, pose10_to_matrix
from cage.data.sources.synthetic import synthetic_episodes
from cage.nn import ConvNetEncoder, ResNetEncoder
from cage.policies import CAGE, DP, DiffusionPolicy, RISELite
from cage.policies.rise_lite import MOVED_CLOUD
from tests.test_policy_cage import batch_for, tiny_cage

TINY_DP = dict(image_size=56, resize_size=64, resnet="resnet18", feature_dim=16, unet_down_dims=(16, 32, 64))
TINY_RISE = dict(
    image_size=32,
    resize_size=32,
    point_channels=(16, 32, 32, 32),
    token_dim=32,
    transformer_heads=2,
    encoder_layers=1,
    ff_dim=64,
    unet_down_dims=(16, 32),
    unet_step_embed_dim=16,
    num_inference_steps=4,
)


def assert_every_trainable_parameter_gets_a_gradient(policy: torch.nn.Module, batch: dict) -> None:
    loss = policy.compute_loss(batch)
    loss.backward()
    assert torch.isfinite(loss)
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []


# ------------------------------------------------------------------------------------------------------ DP


@pytest.mark.parametrize(("encoder", "encoder_cls"), [("resnet", ResNetEncoder), ("cnn", ConvNetEncoder)])
def test_dp_reads_images_only_and_every_part_trains(encoder: str, encoder_cls: type) -> None:
    torch.manual_seed(0)
    policy = DP(**TINY_DP, encoder=encoder, cnn_channels=(8, 8, 8), num_inference_steps=4)
    assert isinstance(policy.encoder, encoder_cls)
    assert not policy.data_spec.proprio and policy.data_spec.depth_cameras == ()
    assert (policy.obs_horizon, policy.action_horizon) == (2, 16)
    batch = batch_for(policy)
    assert_every_trainable_parameter_gets_a_gradient(policy, batch)
    policy.eval()
    cond = policy.encode_observations(batch)
    assert cond.shape == (2, 2 * 2, 16)  # one feature per camera and frame
    noisy, steps = torch.randn(2, 16, 10), torch.tensor([3, 50])
    other_proprio = {**batch, K.PROPRIO: batch[K.PROPRIO] + 1.0}
    torch.testing.assert_close(
        policy.predict_noise(noisy, steps, cond, other_proprio),
        policy.predict_noise(noisy, steps, cond, batch),
    )
    assert policy.sample_actions(batch).shape == (2, 16, 10)


# ----------------------------------------------------------------------------------------------- RISE-lite


def rise_batch(batch_size: int = 2) -> tuple[dict, torch.Tensor]:
    """A RISE-lite batch from synthetic RGB-D frames, and the camera-to-base extrinsics (4, 4)."""
    episode = next(synthetic_episodes(1, frames_per_episode=max(2, batch_size), image_size=40, seed=2))
    frames = torch.from_numpy(episode.frames["fixed"][:batch_size, None, 4:36, 4:36])  # (B, 1, S, S, 3)
    depth = torch.from_numpy(episode.depth["fixed"][:batch_size, None].astype(np.float32) / 1000.0)
    intrinsics = torch.tensor(episode.intrinsics["fixed"], dtype=torch.float32)
    batch = {
        K.IMAGES: {"fixed": rearrange(frames, "b t h w c -> b t c h w")},
        K.DEPTH: {"fixed": depth},  # (B, 1, H, W) metres
        K.INTRINSICS: {"fixed": intrinsics.expand(batch_size, 3, 3)},
        K.ACTION: torch.randn(batch_size, 20, 10).clamp(-1, 1),
        K.REFERENCE_POSE: torch.eye(4).expand(batch_size, 4, 4),
    }
    return batch, torch.tensor(episode.extrinsics["fixed"], dtype=torch.float32)


def test_rise_lite_declares_an_rgbd_camera_frame_policy_and_every_part_trains() -> None:
    torch.manual_seed(0)
    policy = RISELite(**TINY_RISE)
    spec = policy.data_spec
    assert spec.cameras == ("fixed",) and spec.depth_cameras == ("fixed",) and spec.action_frame == "fixed"
    assert (spec.obs_horizon, spec.action_horizon, spec.action_representation) == (1, 20, "absolute")
    assert not spec.proprio
    batch, _ = rise_batch()
    assert_every_trainable_parameter_gets_a_gradient(policy, batch)
    cond = policy.eval().encode_observations(batch)
    assert cond.shape == (2, 1, 32) and torch.isfinite(cond).all()
    # The cloud matters: the readout changes when the depth does.
    moved = {**batch, K.DEPTH: {"fixed": batch[K.DEPTH]["fixed"] * 0.8}}
    assert not torch.allclose(policy.encode_observations(moved), cond)


def test_rise_lite_predicts_robot_frame_poses(monkeypatch: pytest.MonkeyPatch) -> None:
    policy = RISELite(**TINY_RISE).eval()
    policy.action_codec.set_bounds([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0], 0.11)
    batch, camera_to_base = rise_batch(batch_size=1)
    obs = {
        K.IMAGES: {"fixed": torch.randint(0, 255, (1, 1, 40, 40, 3), dtype=torch.uint8)},
        K.DEPTH: batch[K.DEPTH],
        K.INTRINSICS: batch[K.INTRINSICS],
    }
    with pytest.raises(ValueError, match="camera_to_base"):
        policy.predict_action(obs)  # neither the observation nor a manifest gives the calibration
    policy.data_manifest = {"cameras": {"fixed": {"camera_to_base": camera_to_base.tolist()}}}
    # Pin the sampler to a known camera-frame pose, 0.7 m in front of the camera.
    rotation = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    in_camera = torch.eye(4)
    in_camera[:3, :3], in_camera[:3, 3] = rotation, torch.tensor([0.1, -0.05, 0.7])
    pose = matrix_to_pose10(in_camera, torch.tensor(0.04)).expand(1, 20, 10)
    monkeypatch.setattr(policy, "sample_actions", lambda batch, noise=None: policy.action_codec.encode(pose))
    predicted = policy.predict_action(obs)  # no proprio needed: absolute actions, none read
    torch.testing.assert_close(predicted, change_frame(camera_to_base, pose), atol=1e-5, rtol=0)
    # A fresh calibration in the observation wins over the training data's.
    moved = camera_to_base.clone()
    moved[:3, 3] += torch.tensor([0.0, 0.1, 0.0])
    predicted = policy.predict_action({**obs, K.EXTRINSICS: {"fixed": moved[None]}})
    torch.testing.assert_close(predicted[..., 1], change_frame(camera_to_base, pose)[..., 1] + 0.1)
    with pytest.raises(KeyError, match="depth"):
        policy.predict_action({K.IMAGES: obs[K.IMAGES]})


@pytest.mark.parametrize("cls", [DP, RISELite])
def test_export_round_trip_keeps_weights_and_calibration(cls: type, tmp_path: Path) -> None:
    torch.manual_seed(0)
    policy = (DP(**TINY_DP, num_inference_steps=2) if cls is DP else RISELite(**TINY_RISE)).eval()
    rgbd, camera_to_base = rise_batch()
    batch = rgbd if cls is RISELite else batch_for(policy)
    policy.data_manifest = {"cameras": {"fixed": {"camera_to_base": camera_to_base.tolist()}}}
    policy.save_pretrained(tmp_path / "policy")
    loaded = DiffusionPolicy.from_pretrained(tmp_path / "policy")
    assert type(loaded) is cls and loaded.data_manifest == policy.data_manifest
    assert loaded.data_spec == policy.data_spec
    torch.manual_seed(1)
    expected = policy.sample_actions(batch)
    torch.manual_seed(1)
    torch.testing.assert_close(loaded.sample_actions(batch), expected)


def test_rise_lite_moves_the_cloud_and_the_actions_together_in_training(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """RISE's spatial augmentation: one rigid motion of a sample's cropped cloud and its action chunk."""
    torch.manual_seed(0)
    policy = RISELite(**TINY_RISE)
    policy.action_codec.set_bounds([-0.7, -0.7, -0.2], [0.7, 0.7, 1.2], 0.11)
    batch, _ = rise_batch()
    poses = policy.action_codec.decode(batch[K.ACTION] * 0.5)  # camera-frame chunks inside the box
    batch[K.ACTION] = policy.action_codec.encode(poses)
    xyz, _, measured = policy.point_cloud(batch)
    moved = policy.move_spatially(batch, generator=torch.Generator().manual_seed(3))
    moved_xyz, _, kept = moved[MOVED_CLOUD]
    moved_poses = policy.action_codec.decode(moved[K.ACTION])
    # The crop is made before the motion: the same points, wherever they go.
    torch.testing.assert_close(kept, measured & policy.point_encoder.in_workspace(xyz))
    assert not torch.allclose(moved_poses[..., :3], poses[..., :3], atol=1e-2)
    torch.testing.assert_close(moved_poses[..., 9], poses[..., 9])  # the gripper width stays
    # The cloud seen from each action's gripper frame is unchanged: cloud and actions moved alike.
    for sample in range(2):
        points, moved_points = xyz[sample, kept[sample]][:50], moved_xyz[sample, kept[sample]][:50]
        frame, _ = pose10_to_matrix(poses[sample])  # (T, 4, 4)
        moved_frame, _ = pose10_to_matrix(moved_poses[sample])
        in_gripper = invert_pose(frame)[:, None, :3, :3] @ (points - frame[:, None, :3, 3])[..., None]
        moved_in_gripper = (
            invert_pose(moved_frame)[:, None, :3, :3]
            @ (moved_points - moved_frame[:, None, :3, 3])[..., None]
        )
        torch.testing.assert_close(moved_in_gripper, in_gripper, atol=1e-4, rtol=0)
        # About the centroid of the crop: it only shifts, by at most 0.2 m per axis.
        shift = moved_xyz[sample, kept[sample]].mean(0) - xyz[sample, kept[sample]].mean(0)
        assert shift.abs().max() <= 0.2 + 1e-4
    # Metres stay float32 in a bf16-mixed fit's autocast region.
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under = policy.move_spatially(batch, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(under[K.ACTION], moved[K.ACTION], atol=1e-5, rtol=0)
    torch.testing.assert_close(under[MOVED_CLOUD][0], moved_xyz, atol=1e-5, rtol=0)
    # A pixel without a finite depth is no point of the cloud and leaves the motion finite.
    batch[K.DEPTH]["fixed"][:, :, 20, 20] = float("nan")
    assert torch.isfinite(policy.move_spatially(batch)[K.ACTION]).all()
    # Only a training loss sees it: not validation's, and not with both ranges 0.
    calls = []
    monkeypatch.setattr(policy, "move_spatially", lambda b: calls.append(1) or b)
    policy.train().compute_loss(batch)
    policy.eval().compute_loss(batch)
    assert calls == [1]
    policy.train()
    policy.spatial_translation = policy.spatial_rotation = 0.0
    policy.compute_loss(batch)
    assert calls == [1]
    with pytest.raises(ValueError, match="spatial augmentation"):
        RISELite(**TINY_RISE, spatial_rotation=-1.0)


def test_rise_lite_refuses_geometric_augmentation_of_its_camera() -> None:
    policy = RISELite(**TINY_RISE)
    policy._trainer = SimpleNamespace(
        datamodule=SimpleNamespace(
            action_codec=None, geometric_augmentation=True, geometric_cameras=("fixed",)
        )
    )
    with pytest.raises(ValueError, match="geometric_augmentation"):
        policy.setup("fit")


# ------------------------------------------------------------------------------------- CAGE's ablated boxes

ABLATIONS = {
    "no_attn_unet": dict(denoiser="film_unet", unet_kernel_size=5),
    "no_perceiver": dict(denoiser="film_unet", unet_kernel_size=5, compressor="average"),
    "no_dinov2": dict(
        denoiser="film_unet", unet_kernel_size=5, compressor="average", encoder="resnet", resnet="resnet18"
    ),
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_cage_ablations_keep_the_proprio_prefix_and_train(name: str) -> None:
    torch.manual_seed(0)
    policy = tiny_cage(**ABLATIONS[name])
    batch = batch_for(policy, batch_size=1)  # 8 frames: the ResNet's backward is slow on a busy CPU
    assert_every_trainable_parameter_gets_a_gradient(policy, batch)
    policy.eval()
    cond = policy.encode_observations(batch)
    tokens = policy.obs_horizon if name == "no_attn_unet" else len(policy.cameras) * policy.obs_horizon
    assert cond.shape == (1, tokens, 32)
    noisy, steps = torch.randn(1, policy.action_horizon, 10), torch.tensor([3])
    other_proprio = {**batch, K.PROPRIO: batch[K.PROPRIO] + 1.0}  # CAGE's prefix, kept by every ablation
    assert not torch.allclose(
        policy.predict_noise(noisy, steps, cond, other_proprio),
        policy.predict_noise(noisy, steps, cond, batch),
    )
    assert policy.sample_actions(batch).shape == (1, policy.action_horizon, 10)


def test_cage_without_the_proprio_prefix_denoises_from_images_alone() -> None:
    torch.manual_seed(0)
    policy = tiny_cage(proprio_prefix=False)
    assert not policy.data_spec.proprio and policy.data_spec.action_representation == "relative"
    batch = batch_for(policy, batch_size=1)
    assert_every_trainable_parameter_gets_a_gradient(policy, batch)
    policy.eval()
    cond = policy.encode_observations(batch)
    noisy, steps = torch.randn(1, policy.action_horizon, 10), torch.tensor([3])
    other_proprio = {**batch, K.PROPRIO: batch[K.PROPRIO] + 1.0}
    prediction = policy.predict_noise(noisy, steps, cond, batch)
    assert prediction.shape == (1, policy.action_horizon, 10)
    torch.testing.assert_close(policy.predict_noise(noisy, steps, cond, other_proprio), prediction)
    other_images = {**batch, K.IMAGES: {c: 255 - v for c, v in batch[K.IMAGES].items()}}
    assert not torch.allclose(
        policy.predict_noise(noisy, steps, policy.encode_observations(other_images), batch), prediction
    )


def test_dp_encoder_choice_is_validated() -> None:
    with pytest.raises(ValueError, match="unknown encoder 'vit'"):
        DP(**TINY_DP, encoder="vit")


def test_cage_box_choices_are_validated() -> None:
    with pytest.raises(ValueError, match="compressor='mean'"):
        tiny_cage(compressor="mean")
    assert isinstance(tiny_cage(encoder="resnet", resnet="resnet18"), CAGE)
