"""DemoDataModule: one LightningDataModule that serves every policy from one shard set.

The policy declares what it needs (`DataSpec`: cameras, T_o, T_a, image sizes, depth, action
representation); the module serves exactly that. Splitting across DDP ranks and DataLoader workers is
done here, explicitly, because Lightning's distributed sampler does nothing for an IterableDataset:

1. Each epoch, the train episodes are permuted with a generator seeded by (seed, epoch): the same
   permutation on every rank. Their windows, episode-major, form one global list of N windows.
2. The list is cut into ``world_size`` contiguous chunks; each is padded with repeats of its own tail
   to ``ceil(N / (world_size * batch_size)) * batch_size``: every rank yields the same number of full
   batches, and every window is served once per epoch across ranks, up to that padding.
3. A rank's batches are split among its DataLoader workers in contiguous whole-batch parts. A worker
   decodes only the episodes its part overlaps, reads only the shards holding them, shuffles windows
   in a buffer, augments and collates (``DataLoader(batch_size=None)``).
"""

from __future__ import annotations

import math
import random
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from cage.constants import IMAGES
from cage.data.actions import ActionCodec
from cage.data.augment import Augmenter, center_crop, sample_seed
from cage.data.manifest import (
    ShardSet,
    box_in_camera_frame,
    check_action_frame,
    check_cameras,
    resolve_shards,
    verify_shards,
)
from cage.data.shards import iter_episodes
from cage.data.spec import DataSpec
from cage.data.windows import (
    DecodedEpisode,
    WindowRef,
    collate_windows,
    epoch_order,
    plan_rank,
    shuffle_buffer,
    split_for_worker,
)

# Our __len__ is exact: each worker serves its own whole batches (see `split_for_worker`).
warnings.filterwarnings("ignore", message="Your `IterableDataset` has `__len__` defined")

# Margin around the xyz range seen in the data when the workspace box is taken from the manifest.
WORKSPACE_MARGIN = 0.05


class WindowStream(IterableDataset):
    """Batches of windows from some episodes of a shard set, for one rank (see the module docstring).

    Args:
        shard_set: the shard set.
        episodes: indices of the episodes to serve.
        spec: what the policy consumes.
        codec: normalization of proprio and actions.
        batch_size: per-rank batch size B.
        rank: this process's global rank.
        world_size: number of ranks.
        shuffle: permute episodes per epoch and shuffle windows (training); otherwise in episode order.
        shuffle_buffer: windows held by the streaming shuffle of each worker.
        augmenter: training augmentation; None for the validation centre crop.
        seed: base seed of episode permutations, shuffles and augmentation.
    """

    def __init__(
        self,
        shard_set: ShardSet,
        episodes: Sequence[int],
        spec: DataSpec,
        codec: ActionCodec,
        batch_size: int,
        *,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = False,
        shuffle_buffer: int = 1000,
        augmenter: Augmenter | None = None,
        seed: int = 42,
    ) -> None:
        super().__init__()
        entries = {e["index"]: e for e in shard_set.episodes}
        missing = sorted(set(episodes) - set(entries))
        if missing or not episodes:
            raise ValueError(
                f"episodes {missing or '[]'} are not in {shard_set.manifest_path}'s selected shards"
            )
        self.shard_set, self.spec, self.codec = shard_set, spec, codec
        self.episodes = sorted(episodes)
        self.batch_size, self.rank, self.world_size = batch_size, rank, world_size
        self.shuffle, self.shuffle_buffer, self.augmenter, self.seed = (
            shuffle,
            shuffle_buffer,
            augmenter,
            seed,
        )
        self.epoch = 0
        self._entries = entries
        self._paths = {path.name: path for path in shard_set.shards}

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose permutation, shuffle and augmentation the next iteration uses."""
        self.epoch = epoch

    @property
    def num_windows(self) -> int:
        """Windows of the served episodes, one per recorded frame, before the padding of full batches."""
        return sum(self._entries[e]["num_frames"] for e in self.episodes)

    def __len__(self) -> int:
        """Batches this rank yields per epoch (the same on every rank)."""
        return math.ceil(self.num_windows / (self.world_size * self.batch_size))

    def plan(self, worker: int = 0, num_workers: int = 1) -> list[WindowRef]:
        """(episode, frame) of every window a worker of this rank serves this epoch, before shuffling."""
        order = epoch_order(self.episodes, self.seed, self.epoch, self.shuffle)
        lengths = [(e, self._entries[e]["num_frames"]) for e in order]
        windows = plan_rank(lengths, self.rank, self.world_size, self.batch_size)
        return split_for_worker(windows, self.batch_size, worker, num_workers)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        windows = self._decoded_windows(self.plan(worker, num_workers))
        if self.shuffle:
            rng = random.Random(sample_seed(self.seed, self.epoch, self.rank, worker))
            windows = shuffle_buffer(windows, self.shuffle_buffer, rng)
        batch = []
        for episode, t in windows:
            batch.append(self._sample(episode, t))
            if len(batch) == self.batch_size:
                yield collate_windows(batch, self.codec)
                batch = []

    def _decoded_windows(self, part: list[WindowRef]) -> Iterator[tuple[DecodedEpisode, int]]:
        frames: dict[int, list[int]] = {}  # episode -> its frames in the part, episodes in plan order
        for episode, t in part:
            frames.setdefault(episode, []).append(t)
        # Read the shards in the order their episodes come up in the plan; records within one shard come
        # in file order (tars stream sequentially), which the shuffle buffer then mixes.
        shards = dict.fromkeys(self._entries[e]["shard"] for e in frames)
        subset = ShardSet(
            self.shard_set.manifest_path, self.shard_set.manifest, tuple(self._paths[s] for s in shards)
        )
        keys = [self._entries[e]["key"] for e in frames]
        depth_scale = float(self.shard_set.manifest["depth_scale"])
        for entry, episode in iter_episodes(subset, keys, self.spec.cameras, self.spec.depth_cameras):
            decoded = DecodedEpisode.from_episode(entry["index"], episode, self.spec, depth_scale)
            for t in frames[decoded.index]:
                yield decoded, t

    def _sample(self, episode: DecodedEpisode, t: int) -> dict[str, Any]:
        sample = episode.window(t, self.spec)
        if self.augmenter is None:
            sample[IMAGES] = {c: center_crop(x, self.spec.image_size) for c, x in sample[IMAGES].items()}
        else:
            # Seeded by the window, not by the worker: augmentation does not depend on the rank/worker layout.
            sample[IMAGES] = self.augmenter(
                sample[IMAGES], sample_seed(self.seed, self.epoch, episode.index, t)
            )
        return sample


class EpochDataLoader(DataLoader):
    """A DataLoader that sets its `WindowStream`'s epoch each time an epoch's iteration starts.

    Lightning calls ``set_epoch`` only on a sampler, and an IterableDataset has none. Workers must not be
    persistent: each iteration starts fresh workers after the epoch is set here, and they receive a copy
    of the dataset that carries it (a persistent worker would keep the first epoch's copy).

    Args:
        dataset: the stream, which batches by itself.
        epoch_fn: returns the current epoch (the trainer's, so resuming from a checkpoint continues the
            epoch sequence), or None to count iterations instead.
        **kwargs: DataLoader arguments other than batching.
    """

    def __init__(
        self, dataset: WindowStream, *, epoch_fn: Callable[[], int | None] | None = None, **kwargs: Any
    ) -> None:
        if kwargs.get("persistent_workers"):
            raise ValueError("EpochDataLoader needs non-persistent workers to pass the epoch to them")
        super().__init__(dataset, batch_size=None, **kwargs)
        self.epoch_fn = epoch_fn
        self._iterations = 0

    def __iter__(self):
        epoch = self.epoch_fn() if self.epoch_fn is not None else None
        self.dataset.set_epoch(self._iterations if epoch is None else epoch)
        self._iterations += 1
        return super().__iter__()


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
        color_jitter: colour-jitter training images (one draw per sample, shared by cameras and frames).
        geometric_augmentation: random perspective + resized crop on ``geometric_cameras`` in training.
        geometric_cameras: cameras that get the geometric augmentation (the fixed ones).
        workspace_low: (x, y, z) lower corner of the normalization box in metres, in the frame the poses
            are served in (``spec.action_frame``: a camera's); None: the xyz range of proprio and actions
            in the manifest statistics, widened by 5 cm on each side (for a camera frame: the axis-aligned
            box around that robot-frame box, through the manifest's ``camera_to_base``).
        workspace_high: (x, y, z) upper corner, given together with ``workspace_low``.
        width_max: gripper width mapped to +1; None: the largest width in the manifest statistics.
        shuffle_buffer: windows per worker in the streaming shuffle.
        seed: seed of the validation split, epoch permutations, shuffling and augmentation.
        spec: what to serve; None takes ``trainer.lightning_module.data_spec`` in `setup`.
    """

    def __init__(
        self,
        shards: str,
        batch_size: int = 16,
        num_workers: int = 2,
        val_episodes: float | int = 0.1,
        color_jitter: bool = True,
        geometric_augmentation: bool = False,
        geometric_cameras: Sequence[str] = ("fixed",),
        workspace_low: list[float] | None = None,
        workspace_high: list[float] | None = None,
        width_max: float | None = None,
        shuffle_buffer: int = 1000,
        seed: int = 42,
        spec: DataSpec | None = None,
    ) -> None:
        super().__init__()
        if batch_size < 1 or num_workers < 0 or shuffle_buffer < 0:
            raise ValueError(
                f"need batch_size >= 1, num_workers >= 0, shuffle_buffer >= 0: got "
                f"{batch_size=} {num_workers=} {shuffle_buffer=}"
            )
        if (workspace_low is None) != (workspace_high is None):
            raise ValueError(
                f"give both workspace_low and workspace_high or neither: {workspace_low=} {workspace_high=}"
            )
        self.shards = shards
        self.batch_size, self.num_workers, self.val_episodes = batch_size, num_workers, val_episodes
        self.color_jitter, self.geometric_augmentation = color_jitter, geometric_augmentation
        self.geometric_cameras = tuple(geometric_cameras)
        self.workspace_low, self.workspace_high, self.width_max = workspace_low, workspace_high, width_max
        self.shuffle_buffer, self.seed, self.spec = shuffle_buffer, seed, spec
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
        verify_shards(shard_set, spec.cameras, spec.depth_cameras)
        self.manifest = shard_set.manifest
        bounds = self._bounds(shard_set, spec.action_frame)
        self.action_codec = ActionCodec(spec.action_representation, *bounds)
        train, val = split_episodes([e["index"] for e in shard_set.episodes], self.val_episodes, self.seed)
        rank, world_size = (self.trainer.global_rank, self.trainer.world_size) if self.trainer else (0, 1)
        common = dict(
            spec=spec, codec=self.action_codec, batch_size=self.batch_size, rank=rank, world_size=world_size
        )
        augmenter = Augmenter(
            spec.image_size,
            color_jitter=self.color_jitter,
            geometric_cameras=self.geometric_cameras if self.geometric_augmentation else (),
        )
        self.train_set = WindowStream(
            shard_set,
            train,
            shuffle=True,
            shuffle_buffer=self.shuffle_buffer,
            augmenter=augmenter,
            seed=self.seed,
            **common,
        )
        self.val_set = WindowStream(shard_set, val, seed=self.seed, **common) if val else None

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

    def _bounds(
        self, shard_set: ShardSet, action_frame: str | None
    ) -> tuple[list[float], list[float], float]:
        stats = shard_set.manifest["stats"]
        if self.workspace_low is not None:
            low, high = list(self.workspace_low), list(self.workspace_high)
        else:
            low = np.minimum(stats["proprio"]["min"][:3], stats["action"]["min"][:3]) - WORKSPACE_MARGIN
            high = np.maximum(stats["proprio"]["max"][:3], stats["action"]["max"][:3]) + WORKSPACE_MARGIN
            if action_frame is not None:
                low, high = box_in_camera_frame(shard_set, action_frame, low, high)
            low, high = low.tolist(), high.tolist()
        width_max = self.width_max
        if width_max is None:
            width_max = max(stats["proprio"]["max"][9], stats["action"]["max"][9])
        return low, high, float(width_max)
