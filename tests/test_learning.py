"""The training path learns: a tiny policy fits a handful of synthetic demonstrations.

Each policy is trained as ``cage fit`` trains it (shards -> `DemoDataModule` -> Lightning `Trainer`, with
`DiffusionEMA`; the data module keeps the decoded episodes after the first epoch, `cache_decoded`, which
serves the same batches), then asked for action chunks through `predict_action` with the recorded raw
frames and poses, as a robot would ask. Its sampled chunks must land several times closer to the
demonstrated ones than a chunk that stays where the gripper is. A normalization that decodes with other
bounds than it encoded with, actions cut from the wrong frames (one frame early already), actions served
in another frame than the camera's a point-cloud policy predicts in, or a loss that does not train brings
the policy below that bar.

The demonstrated chunks come from `replay_episode`, which cuts them from the recorded episodes directly,
not through the data module's windowing, so that a bug there cannot hide behind the same bug in the
reference.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import lightning as L
import numpy as np
import pytest

from cage.callbacks import DiffusionEMA
from cage.data.datamodule import DemoDataModule
from cage.data.episode import Episode
from cage.data.shards import iter_episodes, resolve_shards, write_shards
from cage.data.sources.synthetic import TARGET_HEIGHT, synthetic_episodes
from cage.evaluation.replay import replay_episode
from cage.policies import CAGE, DP, DiffusionPolicy, RISELite

EPISODES, FRAMES, IMAGE_SIZE, COPIES = 2, 12, 16, 2
ACTION_HORIZON = 8
# How many times closer to the demonstrated chunks than the stay-where-you-are chunk (mean xyz error), per
# policy: CAGE measured 3.8; DP 5.5, and 3.2 with actions cut one frame early (checked by hand); RISE-lite
# 5.3, 3.0-3.6 with actions cut one frame early and 0.3 with actions left in the robot frame (by hand).
HOLD_RATIO = {"cage": 3.0, "dp": 4.0, "rise_lite": 4.0}

COMMON = dict(
    action_horizon=ACTION_HORIZON,
    num_train_timesteps=10,
    num_inference_steps=10,
    warmup_steps=20,
    lr=3e-3,
)
TINY_UNET = dict(unet_down_dims=(32, 64), unet_step_embed_dim=32)


def demonstrations(image_size: int) -> list[Episode]:
    """The demonstrations every policy fits, with frames of the given side."""
    return list(synthetic_episodes(EPISODES, frames_per_episode=FRAMES, image_size=image_size, seed=7))


def workspace_box(episodes: list[Episode], camera: str = "fixed", margin: float = 0.04) -> dict:
    """RISE's workspace crop for these demonstrations: the box of their TCP positions and targets in the
    camera's frame, widened by ``margin`` metres. It keeps the gripper, the targets and the table under them
    (about 90 of a frame's 1,024 points). Cropped to the whole table (about 140 tokens of 8 cm), the readout
    barely told the frames apart: a shuffled condition gave nearly the loss of the true one, and the tiny
    RISE-lite came 1.3 times closer than holding still after 1,200 steps."""
    points = []
    for episode in episodes:
        to_camera = np.linalg.inv(episode.extrinsics[camera])
        target = [*episode.metadata["target_xy"], TARGET_HEIGHT]
        xyz = np.concatenate([episode.proprio[:, :3], [target]])
        points.append(xyz @ to_camera[:3, :3].T + to_camera[:3, 3])
    points = np.concatenate(points)
    return {
        "workspace_low": (points.min(0) - margin).tolist(),
        "workspace_high": (points.max(0) + margin).tolist(),
    }


# name -> (a tiny policy, training steps, side of the recorded frames). DP reads no proprioception: at 16 px
# (a 3 x 3 keypoint map) it came only 1.2 times closer than holding still after 800 steps, at 32 px 2.5
# times after 800 and 5.5 after 1,200. RISE-lite reads only the fixed camera's cloud, where the gripper is 2-5
# points at 32 px; with RISE's UNet kernel of 5 it came 2.3 times closer after 1,200 steps, 4.7 after 1,500.
POLICIES: dict[str, tuple[Callable[[], DiffusionPolicy], int, int]] = {
    # make demo's CAGE at a tiny size: keypoint CNN, causal perceiver, Attn-UNet.
    "cage": (
        lambda: CAGE(
            **COMMON,
            obs_horizon=2,
            **TINY_UNET,
            image_size=IMAGE_SIZE - 4,
            resize_size=IMAGE_SIZE,
            encoder="cnn",
            cnn_channels=(16, 16, 16),
            token_dim=32,
            perceiver_layers=1,
            perceiver_heads=2,
            unet_heads=2,
        ),
        800,
        IMAGE_SIZE,
    ),
    # make demo's DP baseline at a tiny size: keypoint CNN per camera, FiLM UNet, no proprioception.
    "dp": (
        lambda: DP(
            **COMMON,
            obs_horizon=2,
            **TINY_UNET,
            image_size=2 * IMAGE_SIZE - 4,
            resize_size=2 * IMAGE_SIZE,
            encoder="cnn",
            cnn_channels=(16, 16, 16),
            feature_dim=32,
        ),
        1200,
        2 * IMAGE_SIZE,
    ),
    # RISE-lite at a tiny size: its cloud cropped to the demonstrations' workspace, 16 cm tokens (RISE's),
    # the post-norm readout transformer, FiLM UNet; no proprioception, absolute actions in the camera frame.
    "rise_lite": (
        lambda: RISELite(
            **COMMON,
            **TINY_UNET,
            image_size=2 * IMAGE_SIZE,
            resize_size=2 * IMAGE_SIZE,
            **workspace_box(demonstrations(2 * IMAGE_SIZE)),
            voxel_size=0.02,
            point_strides=(2, 2, 2),
            point_channels=(16, 32, 32),
            max_tokens=128,
            token_dim=32,
            transformer_heads=2,
            encoder_layers=1,
            ff_dim=64,
            dropout=0.0,
            unet_kernel_size=3,
            # Fitting the demonstrations themselves: RISE's spatial augmentation (+-0.2 m, +-30 degrees)
            # would move them across this tiny scene, whose crop is the demonstrations' own box.
            spatial_translation=0.0,
            spatial_rotation=0.0,
        ),
        1200,
        2 * IMAGE_SIZE,
    ),
}


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Callable[[int], Path]:
    """A few short synthetic demonstrations at a given frame size, each recorded ``COPIES`` times."""
    written: dict[int, Path] = {}

    def shards(image_size: int) -> Path:
        if image_size not in written:
            written[image_size] = tmp_path_factory.mktemp("learning") / f"shards-{image_size}"
            write_shards(demonstrations(image_size) * COPIES, written[image_size], progress=False)
        return written[image_size]

    return shards


def fit(policy: DiffusionPolicy, shards: Path, steps: int) -> DiffusionPolicy:
    """Train as `cage fit` does (EMA included), without logging or checkpoints."""
    datamodule = DemoDataModule(
        str(shards),
        batch_size=EPISODES * FRAMES * COPIES,
        num_workers=0,
        val_episodes=0,
        color_jitter=False,
        cache_decoded=True,
    )
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        gradient_clip_val=1.0,
        callbacks=[DiffusionEMA()],
    )
    trainer.fit(policy, datamodule=datamodule)
    assert trainer.global_step == steps  # it took every step it was asked for
    return policy.eval()


@pytest.mark.parametrize("name", list(POLICIES))
def test_policy_fits_its_demonstrations(name: str, demos: Callable[[int], Path]) -> None:
    make, steps, image_size = POLICIES[name]
    L.seed_everything(0)
    shards = demos(image_size)
    policy = fit(make(), shards, steps)
    shard_set = resolve_shards(shards)
    replays = [
        replay_episode(policy, episode, shard_set.manifest["depth_scale"])
        for entry, episode in iter_episodes(shard_set)
        if entry["index"] < EPISODES  # the first copy of each
    ]
    policy_error = np.mean([r.xyz_error for r in replays])
    hold_error = np.mean([r.hold_error for r in replays])
    assert policy_error * HOLD_RATIO[name] < hold_error, (
        f"{name}: {policy_error=:.4f} m against {hold_error=:.4f} m"
    )
