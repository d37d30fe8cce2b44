"""Episode: the one in-memory schema every data source converts into.

A source (simulation, RH20T folders, a teleoperation log, ...) produces `Episode` objects; the shard
writer stores them and the reader gives them back. Nothing downstream knows where an episode came from.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cage.constants import ACTION_DIM, PROPRIO_DIM

# Camera names become part of file names inside the shards (``<key>.rgb.<camera>.<frame>.jpg``), where a
# dot would split the name; keep them to a safe alphabet.
CAMERA_NAME = re.compile(r"^[A-Za-z0-9_-]+$")

# rot6d rows must be the first two rows of a rotation matrix; a converter that mixes up quaternion
# conventions or units produces rows far outside this tolerance.
_ROT6D_TOLERANCE = 1e-2
_ROTATION_TOLERANCE = 1e-2  # the same for the rotation of a camera's extrinsics


@dataclass
class Episode:
    """One demonstration, all arrays in the robot base frame.

    Args:
        frames: camera -> uint8 (T, H, W, 3) RGB frames.
        proprio: float32 (T, 10) measured TCP pose, xyz (m) + rot6d, then the measured gripper width (m).
        action: float32 (T, 10) commanded TCP target pose + commanded gripper width, same layout.
        timestamps: float64 (T,) seconds, non-decreasing.
        depth: camera -> uint16 (T, H_d, W_d) depth in millimetres (shards record depth_scale = 1000
            units per metre).
        intrinsics: camera -> (3, 3) pinhole matrix of the camera's image (and of its aligned depth).
        extrinsics: camera -> (4, 4) camera-to-base transform, for cameras that are fixed in the scene.
        metadata: JSON-serializable facts about the episode (task, source, ...).
    """

    frames: dict[str, np.ndarray]
    proprio: np.ndarray
    action: np.ndarray
    timestamps: np.ndarray
    depth: dict[str, np.ndarray] = field(default_factory=dict)
    intrinsics: dict[str, np.ndarray] = field(default_factory=dict)
    extrinsics: dict[str, np.ndarray] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """T, the number of time steps."""
        return len(self.timestamps)

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names, in insertion order."""
        return tuple(self.frames)

    def validate(self) -> Episode:
        """Check shapes, dtypes and values; raise one ValueError naming the offending field.

        Returns:
            self, so that a converter can write ``return Episode(...).validate()``.
        """
        timestamps = _array("timestamps", self.timestamps, np.float64, ndim=1)
        num_frames = len(timestamps)
        if num_frames == 0:
            raise ValueError("Episode.timestamps: an episode needs at least one frame, got 0")
        _check_finite("timestamps", timestamps)
        if np.any(np.diff(timestamps) < 0):
            bad = int(np.argmax(np.diff(timestamps) < 0)) + 1
            raise ValueError(f"Episode.timestamps: must be non-decreasing, decreases at frame {bad}")
        for name, dim in (("proprio", PROPRIO_DIM), ("action", ACTION_DIM)):
            poses = _array(name, getattr(self, name), np.float32, shape=(num_frames, dim))
            _check_finite(name, poses)
            _check_rot6d(name, poses)
        if not self.frames:
            raise ValueError("Episode.frames: needs at least one camera")
        for camera, frames in self.frames.items():
            if not isinstance(camera, str) or not CAMERA_NAME.match(camera):
                raise ValueError(f"Episode.frames: camera name {camera!r} must match {CAMERA_NAME.pattern}")
            frames = _array(f"frames[{camera!r}]", frames, np.uint8, ndim=4)
            if frames.shape[0] != num_frames or frames.shape[3] != 3:
                raise ValueError(
                    f"Episode.frames[{camera!r}]: expected shape ({num_frames}, H, W, 3), got {frames.shape}"
                )
        for camera, depth in self.depth.items():
            _known_camera("depth", camera, self.frames)
            depth = _array(f"depth[{camera!r}]", depth, np.uint16, ndim=3)
            if depth.shape[0] != num_frames:
                raise ValueError(
                    f"Episode.depth[{camera!r}]: expected {num_frames} frames, got shape {depth.shape}"
                )
        for name, shape in (("intrinsics", (3, 3)), ("extrinsics", (4, 4))):
            for camera, matrix in getattr(self, name).items():
                _known_camera(name, camera, self.frames)
                matrix = _array(f"{name}[{camera!r}]", matrix, None, shape=shape)
                _check_finite(f"{name}[{camera!r}]", matrix)
        for camera, matrix in self.extrinsics.items():
            where = f"Episode.extrinsics[{camera!r}]"
            if not np.allclose(matrix[3], (0.0, 0.0, 0.0, 1.0)):
                raise ValueError(f"{where}: last row must be (0, 0, 0, 1)")
            # Poses are moved between frames with the inverse of a rigid transform (R^T, -R^T t): a scaled
            # or mirrored matrix (an OpenGL / OpenCV axis flip) would move them wrongly, not fail.
            rotation = np.asarray(matrix[:3, :3], np.float64)
            if not np.allclose(rotation.T @ rotation, np.eye(3), atol=_ROTATION_TOLERANCE):
                raise ValueError(f"{where}: the rotation (3x3 block) is not orthonormal")
            if np.linalg.det(rotation) < 0:
                raise ValueError(f"{where}: the rotation (3x3 block) is a reflection (determinant -1)")
        try:
            json.dumps(self.metadata)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Episode.metadata: must be JSON-serializable ({exc})") from exc
        return self


def _array(name: str, value: Any, dtype: type | None, *, ndim: int | None = None, shape=None) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"Episode.{name}: expected a numpy array, got {type(value).__name__}")
    if dtype is not None and value.dtype != dtype:
        raise ValueError(f"Episode.{name}: expected dtype {np.dtype(dtype).name}, got {value.dtype}")
    if ndim is not None and value.ndim != ndim:
        raise ValueError(f"Episode.{name}: expected {ndim} dimensions, got shape {value.shape}")
    if shape is not None and value.shape != tuple(shape):
        raise ValueError(f"Episode.{name}: expected shape {tuple(shape)}, got {value.shape}")
    return value


def _check_finite(name: str, value: np.ndarray) -> None:
    bad = ~np.isfinite(value)
    if bad.any():
        frame = int(np.argwhere(bad)[0][0])
        raise ValueError(f"Episode.{name}: contains NaN or inf (first at index {frame})")


def _check_rot6d(name: str, poses: np.ndarray) -> None:
    rows = poses[:, 3:9].reshape(-1, 2, 3).astype(np.float64)
    norm_error = np.abs(np.linalg.norm(rows, axis=-1) - 1.0).max(axis=-1)
    dot_error = np.abs((rows[:, 0] * rows[:, 1]).sum(-1))
    bad = np.maximum(norm_error, dot_error) > _ROT6D_TOLERANCE
    if bad.any():
        raise ValueError(
            f"Episode.{name}: rot6d (dims 3:9) must be the first two rows of a rotation matrix; "
            f"frame {int(np.argmax(bad))} is not orthonormal"
        )


def _known_camera(name: str, camera: str, frames: dict[str, np.ndarray]) -> None:
    if camera not in frames:
        raise ValueError(f"Episode.{name}[{camera!r}]: no such camera in frames ({sorted(frames)})")
