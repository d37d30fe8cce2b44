"""Episode -> training windows, and the plan that spreads windows over ranks and DataLoader workers.

A window is one training sample, anchored at frame t ("now"): observation frames t-T_o+1..t (clipped
at 0, i.e. the first frame repeats) and actions t..t+T_a-1 (clipped at T-1: the last action repeats and
``ACTION_IS_PAD`` marks the repeats), as in the official CAGE and RISE code. There is one window per
frame, or, with the official frame filter (`moving_frames`), one per kept frame, windows then running over
consecutive kept frames. Windows are cut from an episode decoded once (`DecodedEpisode`), never re-decoded
per window.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import numpy as np
import torch

from cage.constants import (
    ACTION,
    ACTION_IS_PAD,
    AUGMENT_SEED,
    DEPTH,
    EPISODE_INDEX,
    EXTRINSICS,
    FRAME_INDEX,
    IMAGES,
    INTRINSICS,
    PROPRIO,
    REFERENCE_POSE,
)
from cage.data.actions import ActionCodec, change_frame, invert_pose, pose10_to_matrix, rot6d_to_matrix
from cage.data.augment import preprocess_frames
from cage.data.episode import Episode
from cage.data.spec import DataSpec

WindowRef = tuple[int, int]  # (episode index, frame index t)
T = TypeVar("T")


def window_indices(
    num_frames: int, t: int, obs_horizon: int, action_horizon: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame indices of the window anchored at ``t``.

    Returns:
        obs: int64 (T_o,) t-T_o+1..t clipped at 0.
        action: int64 (T_a,) t..t+T_a-1 clipped at T-1.
        is_pad: bool (T_a,) True where the action index was clipped.
    """
    if not 0 <= t < num_frames:
        raise IndexError(f"frame {t} outside an episode of {num_frames} frames")
    obs = np.clip(np.arange(t - obs_horizon + 1, t + 1), 0, None)
    wanted = np.arange(t, t + action_horizon)
    return obs, np.minimum(wanted, num_frames - 1), wanted > num_frames - 1


def moving_frames(
    proprio: np.ndarray, min_translation: float, min_rotation: float, min_width: float
) -> np.ndarray:
    """The frames that moved since the last kept one: the official CAGE / RISE frame filter.

    Frame 0 is kept; a later frame is kept when, since the last kept frame, its TCP moved more than
    ``min_translation`` metres, turned more than ``min_rotation`` radians (the angle of the relative
    rotation) or its gripper width changed more than ``min_width`` metres. The official code uses
    5 mm, pi / 24 and 5 mm; it drops the frames where a teleoperator (or an expert) holds still.

    Args:
        proprio: (T, 10) measured poses, xyz + rot6d + width.

    Returns:
        int64 (K,) the kept frames, increasing, K >= 1.
    """
    xyz, width = proprio[:, :3].astype(np.float64), proprio[:, 9].astype(np.float64)
    rotation = rot6d_to_matrix(torch.from_numpy(proprio[:, 3:9].astype(np.float64))).numpy()  # (T, 3, 3)
    # cos(angle of R_a^T R_b) = (trace(R_a^T R_b) - 1) / 2, and trace(R_a^T R_b) = sum(R_a * R_b).
    min_trace = 2.0 * np.cos(min_rotation) + 1.0
    kept = [0]
    for t in range(1, len(proprio)):
        last = kept[-1]
        if (
            np.linalg.norm(xyz[t] - xyz[last]) > min_translation
            or float((rotation[t] * rotation[last]).sum()) < min_trace
            or abs(width[t] - width[last]) > min_width
        ):
            kept.append(t)
    return np.asarray(kept, dtype=np.int64)


def action_rows(frames: np.ndarray) -> np.ndarray:
    """The recorded rows whose commands the kept ``frames`` take (`DecodedEpisode.select`).

    A kept frame's action is the command that leads to the next kept frame, the one recorded just before
    it (the last kept frame keeps its own): the kept frame's own command leads only one recorded step on,
    and a window's actions are the moves between consecutive kept frames, as its observations are.

    Args:
        frames: int (K,) kept rows, increasing.

    Returns:
        int64 (K,) rows of the recorded actions.
    """
    frames = np.asarray(frames, dtype=np.int64)
    return np.concatenate([frames[1:] - 1, frames[-1:]])


def chunk_reach(proprio: np.ndarray, action: np.ndarray, action_horizon: int) -> np.ndarray:
    """The largest offset of an action chunk from its reference pose along each axis of that pose's frame.

    The reference of the window at row ``t`` is the proprio pose there (the last observation); its chunk
    is rows t..t+T_a-1 of the actions, clipped at the end as `window_indices` does. The offsets are taken
    in the reference's own frame, as the relative codec encodes them, so they do not depend on the frame
    the poses are recorded in (robot base or a camera).

    Args:
        proprio: (T, 10) measured poses. action: (T, 10) commanded poses. action_horizon: T_a.

    Returns:
        (3,) the largest ``|inv(reference) @ action[t + i]|`` translation per axis, metres.
    """
    num_frames = len(proprio)
    rows = np.minimum(np.arange(num_frames)[:, None] + np.arange(action_horizon), num_frames - 1)  # (T, T_a)
    offsets = action[rows, :3].astype(np.float64) - proprio[:, None, :3].astype(np.float64)  # (T, T_a, 3)
    rotation = rot6d_to_matrix(torch.from_numpy(proprio[:, 3:9].astype(np.float64))).numpy()  # (T, 3, 3)
    local = np.einsum("tji,tkj->tki", rotation, offsets)  # R^T @ offset: (T, T_a, 3) in the reference frame
    return np.abs(local).max(axis=(0, 1))


@dataclass
class DecodedEpisode:
    """One episode in the form windows are cut from, decoded once per pass.

    Attributes:
        index: episode index in the shard set.
        images: camera -> uint8 (T, 3, R, R), centre-cropped and resized to ``spec.resize_size``.
        proprio: float32 (T, 10), not normalized, in the robot frame or ``spec.action_frame``.
        action: float32 (T, 10), not normalized, in the same frame.
        depth: camera -> uint16 (T, H, W) at full resolution, in units of 1 / depth_scale metres.
        depth_scale: depth units per metre.
        intrinsics: camera -> float32 (3, 3).
        extrinsics: camera -> float32 (4, 4) camera-to-base, for the depth cameras and the action frame.
        recorded_frames: int64 (T,) the recorded frame each row comes from (``arange(T)`` until `select`).
    """

    index: int
    images: dict[str, torch.Tensor]
    proprio: torch.Tensor
    action: torch.Tensor
    depth: dict[str, np.ndarray]
    depth_scale: float
    intrinsics: dict[str, torch.Tensor]
    extrinsics: dict[str, torch.Tensor]
    recorded_frames: torch.Tensor

    @classmethod
    def from_episode(cls, index: int, episode: Episode, spec: DataSpec, depth_scale: float) -> DecodedEpisode:
        """Keep what ``spec`` asks for; frames are preprocessed and poses changed of frame here, once."""

        def matrices(source: dict[str, np.ndarray], cameras: Sequence[str]) -> dict[str, torch.Tensor]:
            return {c: torch.tensor(source[c], dtype=torch.float32) for c in cameras if c in source}

        proprio, action = torch.from_numpy(episode.proprio.copy()), torch.from_numpy(episode.action.copy())
        frame = spec.action_frame
        extrinsics = matrices(episode.extrinsics, (*spec.depth_cameras, *([frame] if frame else [])))
        if frame is not None:
            if frame not in extrinsics:
                raise ValueError(
                    f"episode {index}: action_frame {frame!r} needs that camera's extrinsics, which the "
                    f"episode lacks (it has them for {sorted(episode.extrinsics)})"
                )
            # Base -> camera: the inverse of the camera-to-base extrinsics, with this episode's calibration.
            base_to_camera = invert_pose(extrinsics[frame].double())
            proprio = change_frame(base_to_camera, proprio.double()).float()
            action = change_frame(base_to_camera, action.double()).float()
        return cls(
            index=index,
            images={c: preprocess_frames(episode.frames[c], spec.resize_size) for c in spec.cameras},
            proprio=proprio,
            action=action,
            depth={c: episode.depth[c] for c in spec.depth_cameras},
            depth_scale=depth_scale,
            intrinsics=matrices(episode.intrinsics, spec.depth_cameras),
            extrinsics=extrinsics,
            recorded_frames=torch.arange(len(proprio)),
        )

    def select(self, frames: np.ndarray) -> DecodedEpisode:
        """The episode made of some of its rows, in increasing order (the frames a filter keeps), with the
        commands that lead from one kept frame to the next (`action_rows`)."""
        rows = torch.from_numpy(np.asarray(frames, dtype=np.int64))
        if len(rows) == 0 or bool((rows[1:] <= rows[:-1]).any()):
            raise ValueError(f"episode {self.index}: select needs increasing rows, got {rows.tolist()[:8]}")
        return replace(
            self,
            images={c: take_frames(x, rows) for c, x in self.images.items()},
            proprio=self.proprio[rows],
            action=self.action[torch.from_numpy(action_rows(rows.numpy()))],
            depth={c: d[rows.numpy()] for c, d in self.depth.items()},
            recorded_frames=self.recorded_frames[rows],
        )

    @property
    def num_frames(self) -> int:
        return len(self.proprio)

    def window(self, t: int, spec: DataSpec) -> dict[str, Any]:
        """The unbatched, un-normalized sample anchored at row ``t``.

        Returns:
            ``IMAGES``: camera -> uint8 (T_o, 3, R, R) (cropped to S by augmentation or centre crop);
            ``PROPRIO`` (T_o, 10) and ``ACTION`` (T_a, 10) in the robot frame (or ``spec.action_frame``);
            ``ACTION_IS_PAD`` (T_a,); ``EPISODE_INDEX``, ``FRAME_INDEX`` (the recorded frame of row
            ``t``); with depth cameras also ``DEPTH`` camera -> float32 (T_o, H, W) metres and
            ``INTRINSICS`` (3, 3); ``EXTRINSICS`` camera -> (4, 4) for the depth cameras and the action
            frame, where known.
        """
        obs, act, is_pad = window_indices(self.num_frames, t, spec.obs_horizon, spec.action_horizon)
        obs_t, act_t = torch.from_numpy(obs), torch.from_numpy(act)
        sample: dict[str, Any] = {
            IMAGES: {camera: take_frames(frames, obs_t) for camera, frames in self.images.items()},
            PROPRIO: self.proprio[obs_t],
            ACTION: self.action[act_t],
            ACTION_IS_PAD: torch.from_numpy(is_pad),
            EPISODE_INDEX: self.index,
            FRAME_INDEX: int(self.recorded_frames[t]),
        }
        if self.depth:
            sample[DEPTH] = {
                c: torch.from_numpy(d[obs].astype(np.float32) / self.depth_scale)
                for c, d in self.depth.items()
            }
            sample[INTRINSICS] = self.intrinsics
        if self.extrinsics:  # only fixed cameras have a constant camera-to-base transform
            sample[EXTRINSICS] = self.extrinsics
        return sample


def take_frames(frames: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``frames[rows]`` of (N, 3, R, R) frames, in their own memory layout: a view of consecutive rows, else
    whole-frame copies.

    A window's frames are consecutive but where the first frame repeats: those are a slice, which the
    collation then copies once into the batch (callers never write into what this returns). Advanced
    indexing of uint8 frames copies ~15x slower than `index_select`, and on the channels-last memory that
    the resize returns `index_select` is slow too. Values and layout are those of ``frames[rows]``: a
    contiguous copy serves the same values, but the encoder's float arithmetic depends on the layout (make
    demo's training losses parted by step 504).
    """
    first = int(rows[0]) if len(rows) else 0
    if len(rows) and torch.equal(rows, torch.arange(first, first + len(rows))):
        return frames[first : first + len(rows)]
    if frames.is_contiguous(memory_format=torch.channels_last) and not frames.is_contiguous():
        return frames.permute(0, 2, 3, 1).index_select(0, rows).permute(0, 3, 1, 2)
    return frames.index_select(0, rows)


def collate_windows(samples: Sequence[dict[str, Any]], codec: ActionCodec) -> dict[str, Any]:
    """Stack samples into a batch and normalize proprio and actions (the batch contract of cage.constants).

    The reference pose of each sample is its proprio pose at the last observation step (in the frame the
    poses are served in); in the relative representation proprio and actions are both expressed relative
    to it, as in the official code.

    Args:
        samples: windows whose ``IMAGES`` are already cropped to S, or still at R with their
            ``AUGMENT_SEED`` (augmentation after the transfer to the device).
        codec: the normalization.

    Returns:
        ``IMAGES`` camera -> uint8 (B, T_o, 3, S, S), ``PROPRIO`` (B, T_o, 10), ``ACTION`` (B, T_a, 10),
        ``ACTION_IS_PAD`` (B, T_a), ``REFERENCE_POSE`` (B, 4, 4), ``EPISODE_INDEX`` / ``FRAME_INDEX`` (B,)
        and, for depth cameras, ``DEPTH`` (B, T_o, H, W), ``INTRINSICS`` (B, 3, 3), ``EXTRINSICS`` (B, 4, 4)
        (the last also for the action frame).
    """
    first = samples[0]
    proprio = torch.stack([s[PROPRIO] for s in samples])  # (B, T_o, 10)
    action = torch.stack([s[ACTION] for s in samples])  # (B, T_a, 10)
    reference, _ = pose10_to_matrix(proprio[:, -1])  # (B, 4, 4)
    batch: dict[str, Any] = {
        IMAGES: {c: torch.stack([s[IMAGES][c] for s in samples]) for c in first[IMAGES]},
        PROPRIO: codec.encode(proprio, reference),
        ACTION: codec.encode(action, reference),
        ACTION_IS_PAD: torch.stack([s[ACTION_IS_PAD] for s in samples]),
        REFERENCE_POSE: reference,
        EPISODE_INDEX: torch.tensor([s[EPISODE_INDEX] for s in samples], dtype=torch.int64),
        FRAME_INDEX: torch.tensor([s[FRAME_INDEX] for s in samples], dtype=torch.int64),
    }
    for key in (DEPTH, INTRINSICS, EXTRINSICS):
        if key in first:
            batch[key] = {c: torch.stack([s[key][c] for s in samples]) for c in first[key]}
    if AUGMENT_SEED in first:
        batch[AUGMENT_SEED] = [s[AUGMENT_SEED] for s in samples]  # ints: no device copy, no sync to read
    return batch


# ------------------------------------------------------------------------------------------------ planning


def epoch_order(episodes: Sequence[int], seed: int, epoch: int, shuffle: bool) -> list[int]:
    """The episodes of one epoch: a permutation seeded by (seed, epoch), identical on every rank."""
    if not shuffle:
        return sorted(episodes)
    return [int(i) for i in np.random.default_rng([seed, epoch]).permutation(sorted(episodes))]


def plan_rank(
    lengths: Sequence[tuple[int, int]], rank: int, world_size: int, batch_size: int
) -> list[WindowRef]:
    """The windows one rank serves in an epoch.

    The windows of all episodes, in the given episode order (episode-major), form one global list; it is
    cut into ``world_size`` contiguous chunks of near-equal size, and each chunk is padded by repeating
    its own last windows to ``ceil(N / (world_size * batch_size)) * batch_size``, so that every rank
    yields the same number of full batches (DDP would hang otherwise).

    Args:
        lengths: (episode index, number of frames) in epoch order.
        rank: this rank.
        world_size: number of ranks.
        batch_size: per-rank batch size.

    Returns:
        (episode index, frame index) pairs, a multiple of ``batch_size`` long.
    """
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside world_size {world_size}")
    windows = [(episode, t) for episode, num_frames in lengths for t in range(num_frames)]
    if not windows:
        raise ValueError("no windows to plan: the episode list is empty")
    per_rank = math.ceil(len(windows) / (world_size * batch_size)) * batch_size
    chunk = windows[rank * len(windows) // world_size : (rank + 1) * len(windows) // world_size]
    # Fewer windows than ranks leaves a chunk empty: it repeats the last window of the whole list.
    chunk = chunk or windows[-1:]
    # The padding repeats the chunk's tail, whose episode the rank decodes last anyway: no extra decode.
    pad = per_rank - len(chunk)
    repeats = chunk * math.ceil(pad / len(chunk))  # at least `pad` windows, ending with the chunk's last
    return chunk + repeats[len(repeats) - pad :]


def split_for_worker(
    windows: Sequence[WindowRef], batch_size: int, worker: int, num_workers: int
) -> list[WindowRef]:
    """A worker's contiguous share of its rank's windows, a whole number of batches long."""
    num_batches = len(windows) // batch_size
    first, last = worker * num_batches // num_workers, (worker + 1) * num_batches // num_workers
    return list(windows[first * batch_size : last * batch_size])


def shuffle_buffer(items: Iterable[T], size: int, rng: random.Random) -> Iterator[T]:
    """Streaming shuffle: keep up to ``size`` items and emit a random one as each new item arrives."""
    if size <= 1:
        yield from items
        return
    buffer: list[T] = []
    for item in items:
        if len(buffer) < size:
            buffer.append(item)
            continue
        i = rng.randrange(size)
        yield buffer[i]
        buffer[i] = item
    rng.shuffle(buffer)
    yield from buffer
