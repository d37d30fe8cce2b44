"""Where an end-effector pose sits in a recorded vector, and its conversion to cage's 10-D poses.

A converter (`cage.data.sources.lerobot`, ...) is told by a `PoseMapping` which indices of a state or
action vector hold the position, the rotation (in one of `ROTATION_SIZES`'s conventions) and the gripper
width, and gets float32 (T, 10) poses back: xyz (m), rot6d (first two rows of the rotation matrix),
width (m). jsonargparse builds a mapping from ``--state.position [0,1,2] ...``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from cage.data.actions import rot6d_to_matrix

RotationFormat = Literal["quat_xyzw", "quat_wxyz", "axis_angle", "euler", "matrix", "rot6d", "rot6d_columns"]
ROTATION_SIZES = {"quat_xyzw": 4, "quat_wxyz": 4, "axis_angle": 3, "euler": 3, "matrix": 9}
ROTATION_SIZES.update(rot6d=6, rot6d_columns=6)
# Words that mark joint space in a feature's `names` (SO-100 "shoulder_pan.pos", ALOHA "waist", "joint_1",
# "motor_3"): such values are no end-effector pose, whatever indices a mapping picks.
JOINT_WORDS = ("joint", "motor", "shoulder", "elbow", "waist", "qpos")
SUPPORTED = (
    "cage needs end-effector poses in the robot base frame: 3 position indices (metres, or position_scale), "
    f"a rotation ({', '.join(ROTATION_SIZES)}) and a gripper width index; joint positions are not supported"
)


@dataclass
class PoseMapping:
    """Where an end-effector pose and the gripper width sit in a recorded state or action vector.

    Args:
        position: the 3 indices of x, y, z (robot base frame).
        rotation: the indices of the rotation, as many as ``rotation_format`` takes (4, 3, 9 or 6).
        rotation_format: ``quat_xyzw`` or ``quat_wxyz`` (normalized here), ``axis_angle`` (rotation
            vector), ``euler`` (angles in the order of ``euler_axes``), ``matrix`` (3x3 row-major),
            ``rot6d`` (first two rows, cage's layout) or ``rot6d_columns`` (first two columns).
        gripper: the index of the gripper width.
        position_scale: metres per unit of the position values (0.001 for millimetres).
        gripper_scale: metres per unit of the gripper value.
        euler_axes: for ``euler``: three of x, y, z; lowercase extrinsic (fixed axes), uppercase
            intrinsic (rotating axes), as scipy's ``Rotation.from_euler`` reads them.
        degrees: ``euler`` and ``axis_angle`` angles are in degrees.
    """

    position: list[int]
    rotation: list[int]
    rotation_format: RotationFormat
    gripper: int
    position_scale: float = 1.0
    gripper_scale: float = 1.0
    euler_axes: str = "xyz"
    degrees: bool = False

    def check(self, key: str, feature: Mapping[str, Any], where: Path) -> None:
        """One ValueError naming ``where`` (the file declaring the feature) if the mapping cannot apply."""
        joints = [n for n in _names(feature.get("names")) if any(w in n.lower() for w in JOINT_WORDS)]
        if joints:
            raise ValueError(
                f"{where}: features.{key} looks like joint space (names {joints[:3]}); {SUPPORTED}"
            )
        shape = list(feature.get("shape") or [])
        size = ROTATION_SIZES.get(self.rotation_format)
        if size is None:
            raise ValueError(
                f"mapping of {key}: unknown rotation_format {self.rotation_format!r}; {SUPPORTED}"
            )
        if len(self.position) != 3 or len(self.rotation) != size:
            raise ValueError(
                f"mapping of {key}: needs 3 position indices and, for {self.rotation_format}, {size} "
                f"rotation indices; got position {self.position}, rotation {self.rotation}; {SUPPORTED}"
            )
        indices = [*self.position, *self.rotation, self.gripper]
        if (
            len(shape) != 1
            or len(set(indices)) != len(indices)
            or not all(0 <= i < shape[0] for i in indices)
        ):
            raise ValueError(
                f"{where}: features.{key} has shape {shape}; the mapping's indices {indices} do not fit it "
                f"(a vector; distinct indices within it); {SUPPORTED}"
            )
        axes = self.euler_axes
        if self.rotation_format == "euler" and not (
            len(axes) == 3
            and (set(axes) <= set("xyz") or set(axes) <= set("XYZ"))
            and axes[0] != axes[1] != axes[2]
        ):
            raise ValueError(
                f"mapping of {key}: euler_axes {axes!r} must be 3 of x/y/z or of X/Y/Z, no repeat"
            )

    def to_pose10(self, values: np.ndarray) -> np.ndarray:
        """(T, D) feature rows -> float32 (T, 10): xyz (m), rot6d (first two rows), width (m)."""
        values = np.asarray(values, dtype=np.float64)
        rotation = rotation_matrices(
            values[:, self.rotation], self.rotation_format, self.euler_axes, self.degrees
        )
        position = values[:, self.position] * self.position_scale
        width = values[:, [self.gripper]] * self.gripper_scale
        return np.concatenate([position, rotation[:, :2, :].reshape(-1, 6), width], axis=1).astype(np.float32)


def rotation_matrices(values: np.ndarray, fmt: str, axes: str = "xyz", degrees: bool = False) -> np.ndarray:
    """(T, k) rotation parameters in format ``fmt`` (see `PoseMapping`) -> (T, 3, 3) rotation matrices."""
    values = np.asarray(values, dtype=np.float64)
    if fmt in ("quat_xyzw", "quat_wxyz"):
        q = values if fmt == "quat_xyzw" else values[:, [1, 2, 3, 0]]
        with np.errstate(invalid="ignore", divide="ignore"):  # a zero quaternion: NaN, refused by validate
            x, y, z, w = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
        entries = [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ]  # fmt: skip
        return np.stack(entries, axis=1).reshape(-1, 3, 3)
    if fmt in ("axis_angle", "euler") and degrees:
        values = np.radians(values)
    if fmt == "axis_angle":  # Rodrigues, with its series limits near the identity
        theta = np.linalg.norm(values, axis=1)[:, None, None]
        x, y, z = values.T
        zero = np.zeros_like(x)
        k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=1).reshape(-1, 3, 3)
        safe = np.where(theta < 1e-8, 1.0, theta)
        a = np.where(theta < 1e-8, 1.0, np.sin(safe) / safe)
        b = np.where(theta < 1e-8, 0.5, (1 - np.cos(safe)) / safe**2)
        return np.eye(3) + a * k + b * (k @ k)
    if fmt == "euler":
        first, second, third = (_axis_rotation(axis.lower(), values[:, i]) for i, axis in enumerate(axes))
        # Rotating axes compose left to right, fixed axes right to left (scipy's convention).
        return first @ second @ third if axes.isupper() else third @ second @ first
    if fmt == "matrix":
        return values.reshape(-1, 3, 3)
    if fmt in ("rot6d", "rot6d_columns"):  # cage's own Gram-Schmidt; two columns are two rows of R^T
        matrices = rot6d_to_matrix(torch.from_numpy(values)).numpy()
        return matrices if fmt == "rot6d" else matrices.transpose(0, 2, 1)
    raise ValueError(f"unknown rotation format {fmt!r}; expected one of {', '.join(ROTATION_SIZES)}")


def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]  # the plane the rotation turns
    matrix = np.tile(np.eye(3), (len(angle), 1, 1))
    matrix[:, i, i], matrix[:, i, j], matrix[:, j, i], matrix[:, j, j] = c, -s, s, c
    return matrix


def _names(names: Any) -> list[str]:
    """A feature's ``names`` (None, a list, or LeRobot v2.0's {"motors": [...]}) as a flat list."""
    if isinstance(names, Mapping):
        return [n for v in names.values() for n in _names(v)]  # the names, not the group ("motors")
    if isinstance(names, (list, tuple)):
        return [n for v in names for n in _names(v)]
    return [] if names is None else [str(names)]
