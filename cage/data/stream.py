"""WindowStream: the windows of some episodes, for one rank, as an IterableDataset; and its DataLoader.

Splitting across DDP ranks and DataLoader workers is done here, explicitly, because Lightning's
distributed sampler does nothing for an IterableDataset:

1. Each epoch, the episodes are permuted with a generator seeded by (seed, epoch): the same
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
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from cage.constants import AUGMENT_SEED, IMAGES
from cage.data.actions import ActionCodec
from cage.data.augment import Augmenter, center_crop, sample_seed
from cage.data.manifest import ShardSet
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
        augment_in_loader: apply ``augmenter`` here; False serves the uncropped frames with each window's
            seed (``AUGMENT_SEED``), for `Augmenter.augment_batch` after the transfer to the device.
        seed: base seed of episode permutations, shuffles and augmentation.
        frames: episode -> the recorded frames it is made of (those a frame filter keeps, increasing):
            windows are anchored at them and run over them; None keeps every frame.
        cache_decoded: keep each shard's decoded episodes after its first read, so that later epochs of
            this process cut windows without reading or decoding again (the same batches; memory grows
            to every decoded frame the process serves). A DataLoader worker starts from an empty cache
            each epoch, so only in-process loading (``num_workers=0``) gains.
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
        augment_in_loader: bool = True,
        seed: int = 42,
        frames: Mapping[int, np.ndarray] | None = None,
        cache_decoded: bool = False,
    ) -> None:
        super().__init__()
        entries = {e["index"]: e for e in shard_set.episodes}
        missing = sorted(set(episodes) - set(entries))
        if missing or not episodes:
            raise ValueError(
                f"episodes {missing or '[]'} are not in {shard_set.manifest_path}'s selected shards"
            )
        if frames is not None and (unplanned := sorted(set(episodes) - set(frames))):
            raise ValueError(f"episodes {unplanned} have no kept frames listed (frames=...)")
        self.shard_set, self.spec, self.codec = shard_set, spec, codec
        self.episodes = sorted(episodes)
        self.batch_size, self.rank, self.world_size = batch_size, rank, world_size
        self.shuffle, self.shuffle_buffer = shuffle, shuffle_buffer
        self.augmenter, self.augment_in_loader = augmenter, augment_in_loader
        self.seed, self.frames = seed, frames
        self.epoch = 0
        self._entries = entries
        self._paths = {path.name: path for path in shard_set.shards}
        # shard name -> its episodes that this stream serves, decoded, in the shard's file order.
        self._cache: dict[str, list[DecodedEpisode]] | None = {} if cache_decoded else None

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose permutation, shuffle and augmentation the next iteration uses."""
        self.epoch = epoch

    def num_frames(self, episode: int) -> int:
        """Frames of an episode, after the frame filter: its number of windows."""
        return self._entries[episode]["num_frames"] if self.frames is None else len(self.frames[episode])

    @property
    def num_windows(self) -> int:
        """Windows of the served episodes, one per (kept) frame, before the padding of full batches."""
        return sum(self.num_frames(e) for e in self.episodes)

    def __len__(self) -> int:
        """Batches this rank yields per epoch (the same on every rank)."""
        return math.ceil(self.num_windows / (self.world_size * self.batch_size))

    def plan(self, worker: int = 0, num_workers: int = 1) -> list[WindowRef]:
        """(episode, frame) of every window a worker of this rank serves this epoch, before shuffling."""
        order = epoch_order(self.episodes, self.seed, self.epoch, self.shuffle)
        lengths = [(e, self.num_frames(e)) for e in order]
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
        shards = list(dict.fromkeys(self._entries[e]["shard"] for e in frames))
        if self._cache is None:
            episodes = self._decode(shards, list(frames))
        else:
            # A shard is read whole the first time, so that its cached file order is the one a read of
            # any subset of it would yield: the batches do not depend on the cache.
            for shard in shards:
                if shard not in self._cache:
                    served = [e for e in self.episodes if self._entries[e]["shard"] == shard]
                    self._cache[shard] = list(self._decode([shard], served))
            episodes = (decoded for shard in shards for decoded in self._cache[shard])
        for decoded in episodes:
            for t in frames.get(decoded.index, ()):
                yield decoded, t

    def _decode(self, shards: Sequence[str], episodes: Sequence[int]) -> Iterator[DecodedEpisode]:
        """The given episodes, decoded (and frame-filtered), from the given shards in their file order."""
        subset = ShardSet(
            self.shard_set.manifest_path, self.shard_set.manifest, tuple(self._paths[s] for s in shards)
        )
        keys = [self._entries[e]["key"] for e in episodes]
        depth_scale = float(self.shard_set.manifest["depth_scale"])
        for entry, episode in iter_episodes(subset, keys, self.spec.cameras, self.spec.depth_cameras):
            decoded = DecodedEpisode.from_episode(entry["index"], episode, self.spec, depth_scale)
            yield decoded if self.frames is None else decoded.select(self.frames[decoded.index])

    def _sample(self, episode: DecodedEpisode, t: int) -> dict[str, Any]:
        sample = episode.window(t, self.spec)
        if self.augmenter is None:
            sample[IMAGES] = {c: center_crop(x, self.spec.image_size) for c, x in sample[IMAGES].items()}
            return sample
        # Seeded by the window, not by the worker: augmentation does not depend on the rank/worker layout.
        seed = sample_seed(self.seed, self.epoch, episode.index, t)
        if self.augment_in_loader:
            sample[IMAGES] = self.augmenter(sample[IMAGES], seed)
        else:
            sample[AUGMENT_SEED] = seed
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
