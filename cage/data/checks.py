"""Problems in a shard set's episodes that would silently hurt training, each with its episode and frame.

`find_problems` looks for a camera whose frames never change, repeated timestamps and gaps, commanded
positions outside the workspace box, a gripper width that never changes, and an object whose recorded
position (the simulator records them in each episode's metadata) projects outside a fixed camera's crop.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cage.data.actions import invert_pose
from cage.data.augment import eval_crop_source_pixels
from cage.data.episode import Episode

FROZEN_LEVEL = 0.5  # mean |frame - first frame| (of 255) below which a camera's frames never changed
GAP_FACTOR = 1.5  # a time step longer than this many frame periods is a gap
STUCK_WIDTH = 1e-4  # m: a gripper width whose range stays below this never changed


@dataclass(frozen=True)
class Problem:
    """Something in the data that would silently hurt training."""

    kind: str  # frozen_camera | repeated_timestamps | timestamp_gap | outside_workspace | stuck_width |
    # object_outside_crop
    episode: int
    frame: int | None
    message: str


def find_problems(
    index: int,
    episode: Episode,
    fps: float,
    box: tuple[np.ndarray, np.ndarray, str],
    crops: Mapping[str, int],
    resize_size: int,
    action: np.ndarray | None = None,
) -> list[Problem]:
    """Everything that looks wrong in one decoded episode.

    Args:
        index: the episode's index.
        episode: the episode, every camera decoded.
        fps: the recording rate (the manifest's).
        box: (low, high, where it comes from) of the workspace box commanded positions must stay in.
        crops: fixed camera -> the side of the crop the policy sees (checked where objects are recorded).
        resize_size: the side the centre square is resized to before the crop.
        action: (T, 10) the commanded poses in the frame of ``box`` (a policy's `DataSpec.action_frame`);
            None: the episode's, in the robot frame.
    """
    problems = [*_frozen_cameras(index, episode), *_timestamps(index, episode.timestamps, fps)]
    low, high, where = box
    xyz = (episode.action if action is None else action)[:, :3].astype(np.float64)
    outside = np.flatnonzero(((xyz < low) | (xyz > high)).any(axis=1))
    if outside.size:
        worst = outside[np.argmax(np.maximum(low - xyz[outside], xyz[outside] - high).max(axis=1))]
        problems.append(Problem(
            "outside_workspace", index, int(outside[0]),
            f"episode {index}: commanded xyz outside the workspace box ({where}: low {_fmt(low)}, high "
            f"{_fmt(high)} m) at {outside.size} frames, from frame {outside[0]}; the farthest, frame "
            f"{worst}: {_fmt(xyz[worst])} m",
        ))  # fmt: skip
    for name, poses in (("commanded", episode.action), ("measured", episode.proprio)):
        width = poses[:, 9]
        if len(width) > 1 and float(np.ptp(width)) < STUCK_WIDTH:
            problems.append(Problem(
                "stuck_width", index, 0,
                f"episode {index}: the {name} gripper width stays at {width[0]:.4f} m over all "
                f"{len(width)} frames",
            ))  # fmt: skip
    for camera, side in crops.items():
        problems += _objects_outside_crop(index, episode, camera, side, resize_size)
    return problems


def _frozen_cameras(index: int, episode: Episode) -> Iterator[Problem]:
    for camera, frames in episode.frames.items():
        if len(frames) < 2:
            continue
        first = frames[0].astype(np.int16)
        change = max(float(np.abs(f.astype(np.int16) - first).mean()) for f in frames[1:])
        if change < FROZEN_LEVEL:
            yield Problem(
                "frozen_camera", index, 0,
                f"episode {index}: camera {camera!r} never changes over its {len(frames)} frames "
                f"(largest mean difference to frame 0: {change:.2f} of 255)",
            )  # fmt: skip


def _timestamps(index: int, timestamps: np.ndarray, fps: float) -> Iterator[Problem]:
    steps = np.diff(timestamps)
    repeated = np.flatnonzero(steps <= 0) + 1
    if repeated.size:
        yield Problem(
            "repeated_timestamps", index, int(repeated[0]),
            f"episode {index}: {repeated.size} frames repeat the previous frame's timestamp (or go back), "
            f"from frame {repeated[0]}",
        )  # fmt: skip
    gaps = np.flatnonzero(steps > GAP_FACTOR / fps) + 1
    if gaps.size:
        yield Problem(
            "timestamp_gap", index, int(gaps[0]),
            f"episode {index}: {gaps.size} gaps in the timestamps (a step over {GAP_FACTOR:g} frame periods "
            f"of {1 / fps:.3g} s), from frame {gaps[0]}; the longest {steps.max():.3g} s",
        )  # fmt: skip


def _objects_outside_crop(
    index: int, episode: Episode, camera: str, side: int, resize_size: int
) -> Iterator[Problem]:
    """Recorded object positions (the simulator's metadata) that project outside ``camera``'s crop."""
    if camera not in episode.intrinsics or camera not in episode.extrinsics:
        return
    metadata = episode.metadata
    final = (metadata.get("task_info") or {}).get("object_xyz")
    points = []  # (what, frame, xyz)
    for name, state in ((metadata.get("init") or {}).get("objects") or {}).items():
        if "xy" in state:
            z = state.get("z", final[2] if final is not None else 0.0)
            points.append((f"object {name!r} at the start", 0, [*state["xy"], z]))
    if final is not None:
        points.append(("the object at the end", episode.num_frames - 1, final))
    height, width = episode.frames[camera].shape[1:3]
    rows, cols = eval_crop_source_pixels(height, width, side, resize_size)
    base_to_camera = invert_pose(torch.as_tensor(episode.extrinsics[camera], dtype=torch.float64)).numpy()
    intrinsics = np.asarray(episode.intrinsics[camera], dtype=np.float64)
    for what, frame, xyz in points:
        x, y, z = base_to_camera[:3, :3] @ np.asarray(xyz, float) + base_to_camera[:3, 3]
        u, v = (
            (intrinsics[0, 0] * x / z + intrinsics[0, 2], intrinsics[1, 1] * y / z + intrinsics[1, 2])
            if z > 0
            else (math.nan,) * 2
        )
        if not (rows[0] <= v <= rows[-1] and cols[0] <= u <= cols[-1]):
            yield Problem(
                "object_outside_crop", index, frame,
                f"episode {index}: {what} ({_fmt(xyz)} m) projects to pixel (u {u:.0f}, v {v:.0f}) of camera "
                f"{camera!r}, outside the {side} px crop the policy sees (rows {rows[0]:.0f}-{rows[-1]:.0f}, "
                f"columns {cols[0]:.0f}-{cols[-1]:.0f})",
            )  # fmt: skip


def _fmt(values: Any) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in values) + ")"
