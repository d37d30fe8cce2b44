"""How far sampled action chunks are from the demonstrated ones: the val/ and test/ metrics."""

from __future__ import annotations

import torch

from cage.data.actions import pose10_to_matrix, rotation_angle

ACTION_ERRORS = ("xyz_error_m", "rotation_error_deg", "width_error_m")


def pose_errors(predicted: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, T, 10) absolute poses (xyz, rot6d, width) in one frame -> per-sample errors (B,), each the mean
    over the chunk: ``ACTION_ERRORS`` (metres, degrees of the relative rotation's angle, metres)."""
    pose_p, width_p = pose10_to_matrix(predicted)
    pose_t, width_t = pose10_to_matrix(target)
    errors = (
        (pose_p[..., :3, 3] - pose_t[..., :3, 3]).norm(dim=-1),
        torch.rad2deg(rotation_angle(pose_p[..., :3, :3], pose_t[..., :3, :3])),
        (width_p - width_t).abs(),
    )
    return {name: error.mean(dim=-1) for name, error in zip(ACTION_ERRORS, errors, strict=True)}
