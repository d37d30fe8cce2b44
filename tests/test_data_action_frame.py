"""`DataSpec.action_frame`: poses served in a fixed camera's frame, their bounds, and the errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cage.constants import ACTION, EPISODE_INDEX, EXTRINSICS, FRAME_INDEX, PROPRIO, REFERENCE_POSE
from cage.data.actions import change_frame, invert_pose, pose10_to_matrix
from cage.data.datamodule import DemoDataModule
from cage.data.shards import ShardError, iter_episodes, resolve_shards
from cage.data.spec import DataSpec
from cage.data.windows import window_indices

SPEC = DataSpec(
    cameras=("fixed",),
    obs_horizon=2,
    action_horizon=3,
    image_size=24,
    resize_size=32,
    action_representation="absolute",
    action_frame="fixed",
)
RISE_BOX = dict(workspace_low=[-0.5, -0.5, 0.0], workspace_high=[0.5, 0.5, 1.0])


def datamodule_for(shards: Path, spec: DataSpec = SPEC, **kwargs) -> DemoDataModule:
    datamodule = DemoDataModule(str(shards), batch_size=4, num_workers=0, val_episodes=2, spec=spec, **kwargs)
    datamodule.trainer = SimpleNamespace(global_rank=0, world_size=1, current_epoch=0)
    datamodule.setup("fit")
    return datamodule


@pytest.mark.parametrize("representation", ["absolute", "relative"])
def test_poses_are_served_in_the_camera_frame(synthetic_shards: Path, representation: str) -> None:
    spec = DataSpec(**{**SPEC.__dict__, "action_representation": representation})
    datamodule = datamodule_for(synthetic_shards, spec, **RISE_BOX)
    raw = {entry["index"]: episode for entry, episode in iter_episodes(resolve_shards(synthetic_shards))}
    codec = datamodule.action_codec
    batch = next(iter(datamodule.val_dataloader()))
    camera_to_base = batch[EXTRINSICS]["fixed"]  # (B, 4, 4), served for the action frame
    for i, (episode, t) in enumerate(
        zip(batch[EPISODE_INDEX].tolist(), batch[FRAME_INDEX].tolist(), strict=True)
    ):
        episode_raw = raw[episode]
        np.testing.assert_allclose(camera_to_base[i].numpy(), episode_raw.extrinsics["fixed"], atol=1e-6)
        _, action_index, _ = window_indices(episode_raw.num_frames, t, spec.obs_horizon, spec.action_horizon)
        in_camera = codec.decode(batch[ACTION][i], batch[REFERENCE_POSE][i])
        # Back through the extrinsics: the demonstration's robot-frame actions.
        robot = change_frame(camera_to_base[i], in_camera)
        np.testing.assert_allclose(robot.numpy(), episode_raw.action[action_index], atol=1e-5)
        assert (in_camera[:, 2] > 0.3).all()  # in front of the camera, not at the base's origin
        # The reference pose is the last observed TCP pose, in the camera frame too.
        expected = (
            invert_pose(camera_to_base[i]) @ pose10_to_matrix(torch.from_numpy(episode_raw.proprio[t]))[0]
        )
        torch.testing.assert_close(batch[REFERENCE_POSE][i], expected, atol=1e-5, rtol=0)
        proprio = codec.decode(batch[PROPRIO][i], batch[REFERENCE_POSE][i])[-1]
        torch.testing.assert_close(pose10_to_matrix(proprio)[0], expected, atol=1e-5, rtol=0)


def test_default_bounds_enclose_every_camera_frame_pose(synthetic_shards: Path) -> None:
    datamodule = datamodule_for(synthetic_shards)
    camera_to_base = np.asarray(datamodule.manifest["cameras"]["fixed"]["camera_to_base"])
    low, high = datamodule.action_codec.workspace_low.numpy(), datamodule.action_codec.workspace_high.numpy()
    for _, episode in iter_episodes(resolve_shards(synthetic_shards)):
        for poses in (episode.action, episode.proprio):
            xyz = (np.linalg.inv(camera_to_base) @ np.c_[poses[:, :3], np.ones(len(poses))].T)[:3].T
            assert (xyz > low).all() and (xyz < high).all()
    # A box in the camera frame, not the robot frame's: the camera looks down from 0.9 m.
    assert high[2] > 0.6


def test_a_camera_without_extrinsics_cannot_be_the_action_frame(synthetic_shards: Path) -> None:
    spec = DataSpec(**{**SPEC.__dict__, "cameras": ("in_hand",), "action_frame": "in_hand"})
    with pytest.raises(ShardError, match=r"manifest\.json: action_frame 'in_hand' needs .* extrinsics"):
        datamodule_for(synthetic_shards, spec)


def test_default_bounds_need_a_single_calibration(synthetic_shards: Path, tmp_path: Path) -> None:
    old = shutil.copytree(synthetic_shards, tmp_path / "set")
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["cameras"]["fixed"]["camera_to_base"] = None  # calibrations that differ between episodes
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ShardError, match="camera_to_base for 'fixed'.*workspace_low"):
        datamodule_for(old)
    datamodule_for(old, **RISE_BOX)  # an explicit camera-frame box is enough
