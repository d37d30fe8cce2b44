"""DemoDataModule: one LightningDataModule that serves every policy from one shard set.

The policy declares what it needs (`DataSpec`: cameras, T_o, T_a, image sizes, depth, action
representation); the module serves exactly that: it checks the shards against the spec, holds out
validation episodes, builds the action codec, optionally keeps only the frames where the robot moved,
and serves each split through a `WindowStream` (`cage.data.stream`: ranks, workers, epochs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info
from torch.utils.data import DataLoader

from cage.constants import AUGMENT_SEED, IMAGES
from cage.data.actions import ActionCodec
from cage.data.augment import Augmenter
from cage.data.manifest import (
    ShardSet,
    box_in_camera_frame,
    check_action_frame,
    check_cameras,
    demonstration_box,
    resolve_shards,
    verify_shards,
)
from cage.data.spec import DataSpec
from cage.data.stream import EpochDataLoader, WindowStream
from cage.data.windows import action_rows, chunk_reach, moving_frames

MIN_REACH = 1e-3  # m: the default reach of an axis the demonstrations' commands never move along


def split_episodes(
    episodes: Sequence[int], val_episodes: float | int, seed: int
) -> tuple[list[int], list[int]]:
    """Hold out whole episodes for validation, deterministically from ``seed``.

    Args:
        episodes: all episode indices.
        val_episodes: a value in (0, 1) is a fraction (rounded, at least one episode when there are two
            or more); a whole number >= 1 is a count; 0 disables validation.
        seed: seed of the split.

    Returns:
        (train episodes, validation episodes), each sorted.
    """
    num = len(episodes)
    if isinstance(val_episodes, bool) or not val_episodes >= 0:
        raise ValueError(f"val_episodes must be a fraction in [0, 1) or a count, got {val_episodes=}")
    if val_episodes == 0 or (val_episodes < 1 and num < 2):
        count = 0
    elif val_episodes < 1:
        count = min(max(1, round(val_episodes * num)), num - 1)
    elif float(val_episodes).is_integer() and val_episodes < num:
        count = int(val_episodes)
    else:
        raise ValueError(
            f"{val_episodes=} must be a fraction in (0, 1) or a whole count below {num} episodes"
        )
    order = [int(i) for i in np.random.default_rng(seed).permutation(sorted(episodes))]
    return sorted(order[count:]), sorted(order[:count])


class DemoDataModule(L.LightningDataModule):
    """Windows of demonstration episodes from a shard set, as the policy's `DataSpec` asks.

    Batches follow `cage.constants`: ``images`` camera -> uint8 (B, T_o, 3, S, S), ``proprio`` (B, T_o, 10),
    ``action`` (B, T_a, 10) normalized by ``action_codec``, ``action_is_pad`` (B, T_a), ``reference_pose``
    (B, 4, 4), ``episode_index`` / ``frame_index`` (B,), and for ``spec.depth_cameras`` ``depth``
    (B, T_o, H, W) metres, ``intrinsics`` (B, 3, 3), ``extrinsics`` (B, 4, 4).

    Args:
        shards: the shard set: a folder with manifest.json, a glob or a brace pattern of its tar files.
        batch_size: batch size per rank.
        num_workers: DataLoader worker processes per rank (0: load in the main process).
        val_episodes: episodes held out for validation, by episode (unlike the official code, whose
            validation overlaps training): a fraction in (0, 1) (at least one episode when there are two
            or more), a whole count, or 0 for no validation.
        filter_frames: serve only the frames where the robot moved, as the official CAGE / RISE code
            does (`moving_frames`), in training and validation: a window's observations and actions are
            then consecutive kept frames, and the expert's or operator's still holds are gone.
        frame_filter_thresholds: (translation m, rotation rad, width m) of which a frame must exceed one
            since the last kept frame to be kept; the official 5 mm, pi / 24, 5 mm.
        color_jitter: colour-jitter training images (one draw per sample, shared by cameras and frames).
        color_jitter_p: the probability that a sample is colour-jittered (CAGE's official 0.8; RISE's 0.2).
        hue_jitter: the colour jitter's hue range (official: 0.1). 0 skips its RGB-HSV round trip, over
            half of the loader's time on 2 CPU cores.
        geometric_augmentation: random perspective + resized crop on ``geometric_cameras`` in training.
        geometric_cameras: cameras that get the geometric augmentation (the fixed ones).
        augment_on: where training augmentation runs. "loader": in the DataLoader workers, per sample;
            "device": after the batch is moved to the training device (`on_after_batch_transfer`), per
            sample with the same seeds, so the batches are the same: the workers only decode, and the
            colour jitter, which bounds a worker at ~30 samples/s on a CPU core at 224 px (`make bench`),
            runs on the GPU; "auto": "device" when training on a GPU, "loader" otherwise.
        workspace_low: (x, y, z) lower corner of the normalization box in metres, in the frame the poses
            are served in (``spec.action_frame``: a camera's); None: the xyz range of proprio and actions
            in the manifest statistics, widened by 5 cm on each side (for a camera frame: the axis-aligned
            box around that robot-frame box, through the manifest's ``camera_to_base``).
        workspace_high: (x, y, z) upper corner, given together with ``workspace_low``.
        width_max: gripper width mapped to +1; None: the largest width in the manifest statistics.
        reach: metres of relative translation mapped to 1 per axis of the reference pose's frame
            (relative actions; one value or 3); None: the largest offset of a served action chunk from
            its reference along each axis over all episodes (`chunk_reach`), so that the training targets
            fill DDIM's clip range and none leaves it.
        shuffle_buffer: windows per worker in the streaming shuffle.
        cache_decoded: keep the decoded episodes in memory after their first epoch, so that later epochs
            only cut windows (the same batches): for a handful of episodes, where reading and decoding
            them again would be most of a step. Needs ``num_workers=0`` (workers start afresh each epoch).
        seed: seed of the validation split, epoch permutations, shuffling and augmentation.
        spec: what to serve; None takes ``trainer.lightning_module.data_spec`` in `setup`.
    """

    def __init__(
        self,
        shards: str,
        batch_size: int = 16,
        num_workers: int = 2,
        val_episodes: float | int = 0.1,
        filter_frames: bool = False,
        frame_filter_thresholds: tuple[float, float, float] = (0.005, math.pi / 24, 0.005),
        color_jitter: bool = True,
        color_jitter_p: float = 0.8,
        hue_jitter: float = 0.1,
        geometric_augmentation: bool = False,
        geometric_cameras: Sequence[str] = ("fixed",),
        augment_on: Literal["auto", "loader", "device"] = "auto",
        workspace_low: list[float] | None = None,
        workspace_high: list[float] | None = None,
        width_max: float | None = None,
        reach: float | Sequence[float] | None = None,
        shuffle_buffer: int = 1000,
        cache_decoded: bool = False,
        seed: int = 42,
        spec: DataSpec | None = None,
    ) -> None:
        super().__init__()
        if batch_size < 1 or num_workers < 0 or shuffle_buffer < 0:
            raise ValueError(
                f"need batch_size >= 1, num_workers >= 0, shuffle_buffer >= 0: got "
                f"{batch_size=} {num_workers=} {shuffle_buffer=}"
            )
        if len(frame_filter_thresholds) != 3 or min(frame_filter_thresholds) < 0:
            raise ValueError(
                "frame_filter_thresholds must be 3 values >= 0 (translation m, rotation rad, width m), got "
                f"{frame_filter_thresholds}"
            )
        if not 0.0 <= color_jitter_p <= 1.0:
            raise ValueError(f"color_jitter_p is a probability, got {color_jitter_p=}")
        if augment_on not in ("auto", "loader", "device"):
            raise ValueError(f"augment_on must be 'auto', 'loader' or 'device', got {augment_on!r}")
        if cache_decoded and num_workers:
            raise ValueError(
                f"cache_decoded needs num_workers=0 (got {num_workers}): DataLoader workers start afresh "
                "each epoch and would drop what they cached"
            )
        if (workspace_low is None) != (workspace_high is None):
            raise ValueError(
                f"give both workspace_low and workspace_high or neither: {workspace_low=} {workspace_high=}"
            )
        self.shards = shards
        self.batch_size, self.num_workers, self.val_episodes = batch_size, num_workers, val_episodes
        self.filter_frames, self.frame_filter_thresholds = filter_frames, tuple(frame_filter_thresholds)
        self.color_jitter, self.color_jitter_p, self.hue_jitter = color_jitter, color_jitter_p, hue_jitter
        self.geometric_augmentation = geometric_augmentation
        self.geometric_cameras = tuple(geometric_cameras)
        self.augment_on = augment_on
        self.workspace_low, self.workspace_high, self.width_max = workspace_low, workspace_high, width_max
        self.reach = reach
        self.shuffle_buffer, self.cache_decoded = shuffle_buffer, cache_decoded
        self.seed, self.spec = seed, spec
        # Built in `setup`.
        self.manifest: dict[str, Any] | None = None
        self.action_codec: ActionCodec | None = None
        self.train_set: WindowStream | None = None
        self.val_set: WindowStream | None = None

    def setup(self, stage: str | None = None) -> None:
        """Resolve the spec and the shards, check them against each other, build codec and datasets."""
        spec = self._resolve_spec()
        shard_set = resolve_shards(self.shards)
        check_cameras(shard_set, spec.cameras, spec.depth_cameras)
        if spec.action_frame is not None:
            check_action_frame(shard_set, spec.action_frame)
        poses = verify_shards(shard_set, spec.cameras, spec.depth_cameras)
        self.manifest = shard_set.manifest
        frames = self._kept_frames(shard_set, poses) if self.filter_frames else None
        bounds = self._bounds(shard_set, spec.action_frame)
        reach = self.reach
        if reach is None:
            reach = self._reach(poses, frames, spec.action_horizon)
        self.action_codec = ActionCodec(spec.action_representation, *bounds, reach=reach)
        train, val = split_episodes([e["index"] for e in shard_set.episodes], self.val_episodes, self.seed)
        rank, world_size = (self.trainer.global_rank, self.trainer.world_size) if self.trainer else (0, 1)
        common = dict(
            spec=spec,
            codec=self.action_codec,
            batch_size=self.batch_size,
            rank=rank,
            world_size=world_size,
            frames=frames,
            cache_decoded=self.cache_decoded,
        )
        augmenter = Augmenter(
            spec.image_size,
            color_jitter=self.color_jitter,
            hue=self.hue_jitter,
            jitter_p=self.color_jitter_p,
            geometric_cameras=self.geometric_cameras if self.geometric_augmentation else (),
        )
        self.train_set = WindowStream(
            shard_set,
            train,
            shuffle=True,
            shuffle_buffer=self.shuffle_buffer,
            augmenter=augmenter,
            augment_in_loader=self._augment_where() == "loader",
            seed=self.seed,
            **common,
        )
        self.val_set = WindowStream(shard_set, val, seed=self.seed, **common) if val else None

    def _augment_where(self) -> str:
        if self.augment_on != "auto":
            return self.augment_on
        device = getattr(getattr(self.trainer, "strategy", None), "root_device", None)
        return "device" if device is not None and device.type == "cuda" else "loader"

    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """Augment a training batch on its device when the loader left it to us (``augment_on``)."""
        if isinstance(batch, dict) and AUGMENT_SEED in batch:
            seeds = batch.pop(AUGMENT_SEED)
            batch[IMAGES] = self._require(self.train_set).augmenter.augment_batch(batch[IMAGES], seeds)
        return batch

    def train_dataloader(self) -> DataLoader:
        return self._loader(self._require(self.train_set))

    def val_dataloader(self) -> DataLoader | list:
        self._require(self.train_set)
        # No held-out episodes: an empty list makes Lightning skip validation.
        return [] if self.val_set is None else self._loader(self.val_set)

    def test_dataloader(self) -> DataLoader | list:
        """The held-out episodes (there is no separate test split in a demonstration set)."""
        return self.val_dataloader()

    def predict_dataloader(self) -> DataLoader | list:
        return self.val_dataloader()

    def _loader(self, dataset: WindowStream) -> DataLoader:
        return EpochDataLoader(
            dataset,
            epoch_fn=self._trainer_epoch,
            num_workers=self.num_workers,
            pin_memory=torch.cuda.is_available(),
        )

    def _trainer_epoch(self) -> int | None:
        return None if self.trainer is None else self.trainer.current_epoch

    def _require(self, dataset: WindowStream | None) -> WindowStream:
        if dataset is None:
            raise RuntimeError("DemoDataModule.setup() has not run")
        return dataset

    def _resolve_spec(self) -> DataSpec:
        spec = self.spec
        if spec is None and self.trainer is not None:
            spec = getattr(self.trainer.lightning_module, "data_spec", None)
        if not isinstance(spec, DataSpec):
            raise ValueError(
                "DemoDataModule needs a DataSpec: pass spec=..., or fit a LightningModule with a `data_spec`"
            )
        return spec

    def _kept_frames(
        self, shard_set: ShardSet, poses: dict[int, tuple[np.ndarray, np.ndarray]]
    ) -> dict[int, np.ndarray]:
        frames = {
            episode: moving_frames(proprio, *self.frame_filter_thresholds)
            for episode, (proprio, _) in poses.items()
        }
        kept, recorded = sum(map(len, frames.values())), sum(e["num_frames"] for e in shard_set.episodes)
        translation, rotation, width = self.frame_filter_thresholds
        rank_zero_info(
            f"{shard_set.manifest_path.parent}: the frame filter keeps {kept} of {recorded} frames "
            f"({kept / recorded:.0%}): those that moved > {translation:g} m, turned > {rotation:.4g} rad or "
            f"changed width > {width:g} m since the last kept one"
        )
        return frames

    def _reach(
        self,
        poses: dict[int, tuple[np.ndarray, np.ndarray]],
        frames: dict[int, np.ndarray] | None,
        action_horizon: int,
    ) -> list[float]:
        """The relative codec's scale: the longest chunk move per axis over the windows that are served."""
        moves = []
        for episode, (proprio, action) in poses.items():
            if frames is not None:  # what `DecodedEpisode.select` serves
                proprio, action = proprio[frames[episode]], action[action_rows(frames[episode])]
            moves.append(chunk_reach(proprio, action, action_horizon))
        # An axis the commands never move along (a planar task) has no scale of its own; any keeps its
        # offsets, all zero, at zero.
        return np.maximum(np.max(moves, axis=0), MIN_REACH).tolist()

    def _bounds(
        self, shard_set: ShardSet, action_frame: str | None
    ) -> tuple[list[float], list[float], float]:
        stats = shard_set.manifest["stats"]
        if self.workspace_low is not None:
            low, high = list(self.workspace_low), list(self.workspace_high)
        else:
            low, high = demonstration_box(shard_set.manifest)
            if action_frame is not None:
                low, high = box_in_camera_frame(shard_set, action_frame, low, high)
            low, high = low.tolist(), high.tolist()
        width_max = self.width_max
        if width_max is None:
            width_max = max(stats["proprio"]["max"][9], stats["action"]["max"][9])
        return low, high, float(width_max)
