"""Robot observations -> the batch a policy reads: the inference side of `DemoDataModule`.

`DiffusionPolicy.predict_action` takes observations straight from a robot or a simulator; this module
turns them into what a validation batch holds for the policy's `DataSpec` (the same image geometry, depth
and intrinsics of the depth cameras as they are), and says where the calibration of a camera-frame
policy comes from at deployment.
"""

from __future__ import annotations

from typing import Any

import torch

from cage.constants import DEPTH, EXTRINSICS, IMAGES, INTRINSICS, PROPRIO, READY_POSE, READY_WIDTH
from cage.data.augment import eval_transform
from cage.data.manifest import manifest_camera_to_base
from cage.data.spec import DataSpec


def observation_batch(obs: dict[str, Any], spec: DataSpec, device: torch.device | str) -> dict[str, Any]:
    """The observation part of a batch, from raw observations.

    Args:
        obs: ``IMAGES`` camera -> uint8 (B, T_o, H, W, 3) raw RGB frames, any size; for
            ``spec.depth_cameras`` also ``DEPTH`` camera -> (B, T_o, H, W) metres at full resolution and
            ``INTRINSICS`` camera -> (B, 3, 3).
        spec: what the policy reads.
        device: where the tensors go.

    Returns:
        ``IMAGES`` camera -> uint8 (B, T_o, 3, S, S), resized and centre-cropped exactly as validation
        frames; with depth cameras ``DEPTH`` and ``INTRINSICS`` as float32 tensors.
    """
    missing = sorted(set(spec.cameras) - set(obs[IMAGES]))
    if missing:
        raise KeyError(f"predict_action: observation lacks cameras {missing}")
    images = {}
    for camera in spec.cameras:
        frames = torch.as_tensor(obs[IMAGES][camera])  # (B, T_o, H, W, 3)
        b, t = frames.shape[:2]
        crops = eval_transform(frames.flatten(0, 1), spec.image_size, spec.resize_size, spec.frame_resize)
        images[camera] = crops.reshape(b, t, *crops.shape[1:]).to(device)  # (B, T_o, 3, S, S)
    batch: dict[str, Any] = {IMAGES: images}
    for key in (DEPTH, INTRINSICS) if spec.depth_cameras else ():
        lacking = [c for c in spec.depth_cameras if c not in obs.get(key, {})]
        if lacking:
            raise KeyError(f"predict_action: observation lacks {key!r} of cameras {lacking}")
        batch[key] = {
            c: torch.as_tensor(obs[key][c], dtype=torch.float32, device=device) for c in spec.depth_cameras
        }
    return batch


def blank_observation(spec: DataSpec, batch_size: int = 1) -> dict[str, Any]:
    """An observation of the shapes ``spec`` reads, of nothing: grey frames, the ready pose, a flat scene
    0.8 m in front of each depth camera. For warming a policy up (compiling) before the first real one.

    Returns:
        `predict_action`'s input: ``IMAGES`` camera -> uint8 (B, T_o, R, R, 3) with R ``spec.resize_size``,
        ``PROPRIO`` (B, T_o, 10) and, for the depth cameras, ``DEPTH`` (B, T_o, R, R) and ``INTRINSICS``.
    """
    b, t, r = batch_size, spec.obs_horizon, spec.resize_size
    rest = torch.tensor([*READY_POSE, READY_WIDTH])
    obs: dict[str, Any] = {
        IMAGES: {c: torch.full((b, t, r, r, 3), 128, dtype=torch.uint8) for c in spec.cameras},
        PROPRIO: rest.expand(b, t, 10).clone(),
    }
    if spec.depth_cameras:
        intrinsics = torch.tensor([[r, 0.0, (r - 1) / 2], [0.0, r, (r - 1) / 2], [0.0, 0.0, 1.0]])
        obs[DEPTH] = {c: torch.full((b, t, r, r), 0.8) for c in spec.depth_cameras}
        obs[INTRINSICS] = {c: intrinsics.expand(b, 3, 3).clone() for c in spec.depth_cameras}
    return obs


def camera_extrinsics(
    source: dict[str, Any], manifest: dict[str, Any] | None, camera: str, device: torch.device | str
) -> torch.Tensor:
    """Camera-to-base extrinsics (B, 4, 4) or (4, 4) of ``camera``.

    From ``source[EXTRINSICS]`` (a data-module batch, or an observation with a fresh calibration, e.g.
    after the camera moved) when it holds the camera, else the training data's calibration
    (``manifest.json: cameras.<camera>.camera_to_base``).
    """
    if camera in source.get(EXTRINSICS, {}):
        return torch.as_tensor(source[EXTRINSICS][camera], dtype=torch.float32, device=device)
    matrix = None if manifest is None else manifest_camera_to_base(manifest, camera)
    if matrix is None:
        raise ValueError(
            f"poses are in camera {camera!r}'s frame, but neither the observation ({EXTRINSICS!r}) nor the "
            "training data's manifest gives that camera's camera_to_base"
        )
    return torch.tensor(matrix, dtype=torch.float32, device=device)
