"""Pose math and the action codec: the one place where actions are represented and normalized.

A pose is 10-D everywhere in cage: xyz in metres (3), the rotation as rot6d (6), the gripper width in
metres (1), in the robot base frame. rot6d holds the first two *rows* of the rotation matrix and is
decoded by Gram-Schmidt, as the official CAGE code does.

`ActionCodec` maps such poses to the normalized space a policy is trained in and back. It is an
``nn.Module`` only so that its bounds travel with the policy's state dict; it has no parameters.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, get_args

import torch
import torch.nn.functional as F
from torch import nn

from cage.constants import ACTION_DIM
from cage.utils import float32_math

# Workspace bounds of the official CAGE code (utils/constants.py), used when nothing else is known.
DEFAULT_WORKSPACE_LOW = (0.0, -0.5, 0.0)
DEFAULT_WORKSPACE_HIGH = (1.0, 0.5, 0.3)
DEFAULT_WIDTH_MAX = 0.11

Representation = Literal["relative", "absolute", "relative_normalized"]
REPRESENTATIONS: tuple[str, ...] = get_args(Representation)


def matrix_to_rot6d(rotation: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two rows."""
    return rotation[..., :2, :].flatten(-2)


def rot6d_to_matrix(rot6d: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two rows; exact inverse of `matrix_to_rot6d`."""
    a1, a2 = rot6d[..., :3], rot6d[..., 3:6]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-2)


def rotation_angle(r0: torch.Tensor, r1: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (...) angle (rad) of the rotation from ``r0`` to ``r1``."""
    cos = (((r0 * r1).sum((-2, -1)) - 1) / 2).clamp(-1.0, 1.0)  # trace(r0^T r1) = sum of r0 * r1
    return torch.acos(cos)


def pose10_to_matrix(pose10: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 10) -> homogeneous pose (..., 4, 4) and gripper width (...)."""
    pose = torch.zeros(*pose10.shape[:-1], 4, 4, dtype=pose10.dtype, device=pose10.device)
    pose[..., :3, :3] = rot6d_to_matrix(pose10[..., 3:9])
    pose[..., :3, 3] = pose10[..., :3]
    pose[..., 3, 3] = 1.0
    return pose, pose10[..., 9]


def matrix_to_pose10(pose: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """Homogeneous pose (..., 4, 4) and width (...) -> (..., 10)."""
    return torch.cat([pose[..., :3, 3], matrix_to_rot6d(pose[..., :3, :3]), width[..., None]], dim=-1)


@float32_math
def invert_pose(pose: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (..., 4, 4), without a general matrix inverse."""
    rotation_t = pose[..., :3, :3].transpose(-1, -2)
    inverse = torch.zeros_like(pose)
    inverse[..., :3, :3] = rotation_t
    inverse[..., :3, 3] = -(rotation_t @ pose[..., :3, 3:4])[..., 0]
    inverse[..., 3, 3] = 1.0
    return inverse


@float32_math
def change_frame(transform: torch.Tensor, pose10: torch.Tensor) -> torch.Tensor:
    """Express poses in another frame: ``transform @ pose`` for each, the gripper width unchanged.

    Args:
        transform: (4, 4) or (..., 4, 4) rigid transform from the poses' frame to the new one (e.g. the
            inverse camera-to-base extrinsics, to go from the robot base to the camera frame).
        pose10: (..., T, 10) poses.

    Returns:
        (..., T, 10) the same poses in the new frame.
    """
    _check_last_dim(pose10)
    pose, width = pose10_to_matrix(pose10)
    return matrix_to_pose10(transform.to(pose.dtype)[..., None, :, :] @ pose, width)


def _as_reach(reach: float | Sequence[float] | torch.Tensor) -> list[float]:
    """A relative codec's ``reach`` as 3 per-axis values, each > 0; one number applies to every axis (as
    the scalar buffer of folders exported before the per-axis reach)."""
    if isinstance(reach, torch.Tensor):
        reach = reach.tolist()
    values = [float(reach)] if isinstance(reach, (int, float)) else [float(v) for v in reach]
    values = values * 3 if len(values) == 1 else values
    if len(values) != 3 or not all(v > 0 for v in values):
        raise ValueError(f"reach must be one or 3 values > 0 (metres per axis), got {reach=}")
    return values


class ActionCodec(nn.Module):
    """Robot-frame 10-D poses <-> the normalized space the diffusion model works in.

    - ``absolute``: xyz is mapped from the workspace box to [-1, 1] per axis.
    - ``relative``: each pose becomes ``inv(reference) @ pose`` with the reference the TCP pose at the
      last observation; the relative xyz is divided, per axis of the reference's frame, by ``reach``: the
      largest offset of a chunk from its reference along that axis in the training data (`chunk_reach`).
      Training chunks then fill [-1, 1], the range DDIM's ``clip_sample`` keeps, on every axis, whatever
      the references' rotations (or the frame the poses are in), as min-max normalization fills it for
      absolute actions. (The official code divides by the workspace box's extent per axis of the world
      instead: a rotated reference turns an x offset onto an axis of smaller extent, past 1.)
    - ``relative_normalized``: the official code's ``rel``, for policies imported from it: xyz is first
      mapped from the box to [0, 1] per axis, for the poses and the reference alike, and the relative
      pose is taken between those (the rotation then acts on box-scaled coordinates); no further scale.
    - rot6d is left as it is (already in [-1, 1]); width is always absolute, ``2 * w / width_max - 1``.

    No clipping, as in the official code: poses outside the box map outside [-1, 1].

    Args:
        representation: "relative" (CAGE's default), "absolute" or "relative_normalized" (official).
        workspace_low: lower corner (x, y, z) of the workspace box in metres.
        workspace_high: upper corner (x, y, z) of the workspace box in metres.
        width_max: gripper width in metres that maps to +1.
        reach: metres of relative translation that map to 1, per axis of the reference's frame (3 values;
            one applies to all three): `chunk_reach` of the data. None takes the box's diagonal on every
            axis, the longest move between two poses inside it.
    """

    def __init__(
        self,
        representation: Representation = "relative",
        workspace_low: Sequence[float] = DEFAULT_WORKSPACE_LOW,
        workspace_high: Sequence[float] = DEFAULT_WORKSPACE_HIGH,
        width_max: float = DEFAULT_WIDTH_MAX,
        reach: float | Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        if representation not in REPRESENTATIONS:
            raise ValueError(f"unknown {representation=}; expected one of {REPRESENTATIONS}")
        self.representation = representation
        self.register_buffer("workspace_low", torch.zeros(3))
        self.register_buffer("workspace_high", torch.ones(3))
        self.register_buffer("width_max", torch.tensor(1.0))
        self.register_buffer("reach", torch.ones(3))
        self.set_bounds(workspace_low, workspace_high, width_max, reach)

    def set_bounds(
        self,
        low: Sequence[float],
        high: Sequence[float],
        width_max: float,
        reach: float | Sequence[float] | None = None,
    ) -> None:
        """Replace the normalization bounds (the data module's, copied in before training)."""
        low, high, width_max = [float(v) for v in low], [float(v) for v in high], float(width_max)
        if len(low) != 3 or len(high) != 3 or not all(h > lo for lo, h in zip(low, high, strict=True)):
            raise ValueError(
                f"workspace bounds must be 3-D with high > low per axis, got low={low} high={high}"
            )
        if not width_max > 0:
            raise ValueError(f"width_max must be > 0, got {width_max=}")
        reach = _as_reach(math.dist(low, high) if reach is None else reach)
        self.workspace_low.copy_(torch.tensor(low))
        self.workspace_high.copy_(torch.tensor(high))
        self.width_max.fill_(width_max)
        self.reach.copy_(torch.tensor(reach))

    def bounds(self) -> dict[str, list[float] | float]:
        """The bounds as plain numbers (for manifests and exported policies).

        ``xyz_scale`` (normalized units per metre, per axis) is derived, not a setting: it spells the
        normalization out for other tools and lets a loader refuse a folder written with another one.
        """
        return {
            "representation": self.representation,
            "workspace_low": self.workspace_low.tolist(),
            "workspace_high": self.workspace_high.tolist(),
            "width_max": float(self.width_max),
            "reach": self.reach.tolist(),
            "xyz_scale": self._scale().tolist(),
        }

    def _scale(self) -> torch.Tensor:
        """Normalized units per metre of xyz, per axis: box -> [-1, 1] absolute, reach -> 1 relative,
        box -> [0, 1] before the relative transform for relative_normalized."""
        if self.representation == "absolute":
            return 2.0 / (self.workspace_high - self.workspace_low)
        if self.representation == "relative_normalized":
            return 1.0 / (self.workspace_high - self.workspace_low)
        return 1.0 / self.reach

    def _to_unit_box(self, pose: torch.Tensor) -> torch.Tensor:
        """Homogeneous poses (..., 4, 4) with xyz mapped from the box to [0, 1] (relative_normalized)."""
        pose = pose.clone()
        pose[..., :3, 3] = (pose[..., :3, 3] - self.workspace_low) * self._scale()
        return pose

    @property
    def is_relative(self) -> bool:
        """Whether poses are encoded relative to a reference (which encode and decode then need)."""
        return self.representation != "absolute"

    @float32_math
    def encode(self, pose10: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """Robot-frame poses -> normalized.

        Args:
            pose10: (..., T, 10) absolute poses.
            reference: (..., 4, 4) the TCP pose at the last observation; needed by the relative ones.

        Returns:
            (..., T, 10) normalized poses.
        """
        _check_last_dim(pose10)
        pose, width = pose10_to_matrix(pose10)
        width = 2.0 * width / self.width_max - 1.0
        if self.representation == "absolute":
            xyz = (pose[..., :3, 3] - self.workspace_low) * self._scale() - 1.0
            return torch.cat([xyz, matrix_to_rot6d(pose[..., :3, :3]), width[..., None]], dim=-1)
        reference = _require(reference)
        if self.representation == "relative_normalized":
            pose, reference = self._to_unit_box(pose), self._to_unit_box(reference)
        relative = invert_pose(reference)[..., None, :, :] @ pose  # (..., T, 4, 4)
        xyz = relative[..., :3, 3]
        if self.representation == "relative":
            xyz = xyz * self._scale()
        return torch.cat([xyz, matrix_to_rot6d(relative[..., :3, :3]), width[..., None]], dim=-1)

    @float32_math
    def decode(self, normalized: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """Normalized -> robot-frame poses; the inverse of `encode`.

        Args:
            normalized: (..., T, 10) as produced by `encode` or sampled by a policy.
            reference: (..., 4, 4) the TCP pose at the last observation; needed by the relative ones.

        Returns:
            (..., T, 10) absolute poses, with a re-orthonormalized rot6d.
        """
        _check_last_dim(normalized)
        width = (normalized[..., 9] + 1.0) * self.width_max / 2.0
        if self.representation == "absolute":
            xyz = (normalized[..., :3] + 1.0) / self._scale() + self.workspace_low
            rotation = rot6d_to_matrix(normalized[..., 3:9])
            return torch.cat([xyz, matrix_to_rot6d(rotation), width[..., None]], dim=-1)
        reference = _require(reference)
        xyz = normalized[..., :3]
        if self.representation == "relative":
            xyz = xyz / self._scale()
        else:
            reference = self._to_unit_box(reference)
        relative, _ = pose10_to_matrix(torch.cat([xyz, normalized[..., 3:9], width[..., None]], -1))
        pose = reference[..., None, :, :] @ relative
        if self.representation == "relative_normalized":
            pose[..., :3, 3] = pose[..., :3, 3] / self._scale() + self.workspace_low
        return matrix_to_pose10(pose, width)

    def extra_repr(self) -> str:
        return f"representation={self.representation!r}"


def _check_last_dim(x: torch.Tensor) -> None:
    if x.shape[-1] != ACTION_DIM:
        raise ValueError(f"poses must be {ACTION_DIM}-D (xyz, rot6d, width), got shape {tuple(x.shape)}")


def _require(reference: torch.Tensor | None) -> torch.Tensor:
    if reference is None:
        raise ValueError("the relative action representation needs the reference (last observed) TCP pose")
    return reference
