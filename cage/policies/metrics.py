"""How far sampled action chunks are from the demonstrated ones: the val/ and test/ metrics."""

from __future__ import annotations

import torch

from cage.data.actions import pose10_to_matrix

ACTION_ERRORS = ("xyz_error_m", "rotation_error_deg", "width_error_m")


def pose_errors(predicted: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, T, 10) absolute poses (xyz, rot6d, width) in one frame -> per-sample errors (B,), each the mean
    over the chunk: ``ACTION_ERRORS`` (metres, degrees of the relative rotation's angle, metres)."""
    pose_p, width_p = pose10_to_matrix(predicted)
    pose_t, width_t = pose10_to_matrix(target)
    relative = pose_p[..., :3, :3].transpose(-1, -2) @ pose_t[..., :3, :3]
    cos = ((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    errors = (
        (pose_p[..., :3, 3] - pose_t[..., :3, 3]).norm(dim=-1),
        torch.rad2deg(torch.acos(cos)),
        (width_p - width_t).abs(),
    )
    return {name: error.mean(dim=-1) for name, error in zip(ACTION_ERRORS, errors, strict=True)}
