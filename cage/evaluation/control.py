"""Pieces of the closed loop that the simulator rollout and the real-robot runtime share.

- `Policy`: what the loop needs of a policy (every `cage.policies.DiffusionPolicy` provides it);
- `ObservationHistory`: the last T_o frames (RGB, proprioception, depth where the policy reads it),
  initialised by repeating the first one;
- `PostProcess`: what is done to an ensembled command before it is sent.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from cage import constants as K
from cage.data.actions import DEFAULT_WORKSPACE_HIGH, DEFAULT_WORKSPACE_LOW
from cage.data.manifest import demonstration_box


class Policy(Protocol):
    """What a rollout needs of a policy (every `cage.policies.DiffusionPolicy` provides it).

    A policy may also have a ``data_spec`` (`cage.data.spec.DataSpec`): its ``depth_cameras`` get depth
    and calibration in the observations, and an ``action_frame`` camera gets its calibration; and a
    ``reset()``, called before new episodes start.
    """

    cameras: Sequence[str]
    obs_horizon: int
    action_horizon: int

    def predict_action(self, obs: dict[str, Any]) -> torch.Tensor: ...


@dataclass(frozen=True)
class PostProcess:
    """The official post-processing of a command, as far as it applies in simulation.

    Kept from ``eval.py``: xyz clipped to the workspace box (the box actions are normalized in),
    z >= 2 mm, and a width of 5 mm or less becomes 0 (a nearly closed command closes fully).

    Dropped, because they adapt the commands to the authors' hardware and the simulator executes
    commands as given: the calibration ``xyz * SCALE + OFFSET`` and the width factor 1.2; sending a
    gripper command only when the width changes by > 6 mm or closes (a rate limit of the gripper's
    serial link); splitting rotation jumps > pi/16 into several poses within one tick (one
    ``env.step`` takes one pose, and the simulator bounds the motion per tick itself).

    Args:
        workspace_low: lower corner (x, y, z) of the box in metres, robot base frame.
        workspace_high: upper corner (x, y, z) of the box in metres.
        min_z: lowest commanded TCP height in metres.
        close_below: widths at or below this (metres) become 0.
    """

    workspace_low: tuple[float, float, float] = DEFAULT_WORKSPACE_LOW
    workspace_high: tuple[float, float, float] = DEFAULT_WORKSPACE_HIGH
    min_z: float = 0.002
    close_below: float = 0.005

    @classmethod
    def for_policy(cls, policy: Policy) -> PostProcess:
        """The box the policy's actions were normalized in (the official code clips to exactly that).

        For a policy whose actions are in a camera's frame, the robot-frame box around its training
        data's poses instead; without a manifest, the default box.
        """
        codec = getattr(policy, "action_codec", None)
        if codec is None:
            return cls()
        action_frame = getattr(getattr(policy, "data_spec", None), "action_frame", None)
        return cls.for_bounds(codec.bounds(), action_frame, getattr(policy, "data_manifest", None))

    @classmethod
    def for_bounds(
        cls,
        bounds: Mapping[str, Any],
        action_frame: str | None = None,
        manifest: Mapping[str, Any] | None = None,
    ) -> PostProcess:
        """`for_policy` from a policy folder's ``normalizer.json`` bounds (and ``manifest.json``)."""
        if action_frame is not None:
            # That box is in a camera's frame (RISE-lite), commands are in the robot's: clip to the
            # robot-frame box around the training data's poses (the data module's default box).
            if not manifest or "stats" not in manifest:
                return cls()
            return cls(*(_micrometres(corner) for corner in demonstration_box(manifest)))
        return cls(_micrometres(bounds["workspace_low"]), _micrometres(bounds["workspace_high"]))

    def __call__(self, action: np.ndarray) -> np.ndarray:
        """(10,) pose -> (10,) pose that is safe to send."""
        action = np.array(action, dtype=np.float32)
        action[:3] = np.clip(action[:3], self.workspace_low, self.workspace_high)
        action[2] = max(action[2], self.min_z)
        if action[9] <= self.close_below:
            action[9] = 0.0
        return action


def _micrometres(corner) -> tuple[float, float, float]:
    # The codec stores float32, and 0.30000001 reads badly in results.
    return tuple(round(float(v), 6) for v in corner)


class ObservationHistory:
    """The last T_o frames of every camera, of depth and of proprioception, as a batch of one.

    Args:
        cameras: RGB cameras to keep.
        horizon: T_o.
        depth_cameras: cameras whose depth to keep (uint16 millimetres in, float32 metres out).
    """

    def __init__(self, cameras: Sequence[str], horizon: int, depth_cameras: Sequence[str] = ()) -> None:
        self.cameras, self.depth_cameras = tuple(cameras), tuple(depth_cameras)
        self.horizon = horizon
        self._images: dict[str, deque[np.ndarray]] = {c: deque(maxlen=horizon) for c in self.cameras}
        self._depth: dict[str, deque[np.ndarray]] = {c: deque(maxlen=horizon) for c in self.depth_cameras}
        self._proprio: deque[np.ndarray] = deque(maxlen=horizon)
        self._calibration: dict[str, dict[str, np.ndarray]] = {}

    def reset(
        self, obs: Mapping[str, Any], camera_params: Mapping[str, Mapping[str, np.ndarray]] | None = None
    ) -> None:
        """Fill the history with ``obs`` repeated T_o times.

        Args:
            obs: the first observation of the episode.
            camera_params: camera -> {"intrinsics": (3, 3), "extrinsics": (4, 4) camera-to-base}, as
                ``env.camera_params()`` gives them; fixed for the episode and served with every batch.
        """
        self._calibration = {K.INTRINSICS: {}, K.EXTRINSICS: {}} if camera_params else {}
        for camera, params in (camera_params or {}).items():
            self._calibration[K.INTRINSICS][camera] = np.asarray(params["intrinsics"], np.float32)[None]
            self._calibration[K.EXTRINSICS][camera] = np.asarray(params["extrinsics"], np.float32)[None]
        for _ in range(self.horizon):
            self.push(obs)

    def push(self, obs: Mapping[str, Any]) -> None:
        """Append one environment observation, dropping the oldest."""
        missing = [c for c in self.cameras if c not in obs[K.IMAGES]]
        if missing:
            raise KeyError(
                f"the policy observes cameras {missing} that the environment does not render "
                f"(it renders {sorted(obs[K.IMAGES])})"
            )
        for camera in self.cameras:
            # Copies: a renderer may hand out the same buffer every step.
            self._images[camera].append(np.array(obs[K.IMAGES][camera], dtype=np.uint8))
        self._proprio.append(np.array(obs[K.PROPRIO], dtype=np.float32))
        for camera in self.depth_cameras:
            depth = obs.get(K.DEPTH, {}).get(camera)
            if depth is None:
                raise KeyError(f"the policy reads the depth of camera {camera!r}; the environment has none")
            self._depth[camera].append(np.asarray(depth, dtype=np.float32) / 1000.0)  # mm -> m

    def batch(self) -> dict[str, Any]:
        """The observations as `DiffusionPolicy.predict_action` takes them, batch size 1.

        Returns:
            ``IMAGES``: camera -> uint8 (1, T_o, H, W, 3); ``PROPRIO``: float32 (1, T_o, 10); with depth
            cameras ``DEPTH``: camera -> float32 (1, T_o, H, W) metres; with camera parameters
            ``INTRINSICS``: camera -> (1, 3, 3) and ``EXTRINSICS``: camera -> (1, 4, 4).
        """
        batch = {
            K.IMAGES: {c: np.stack(frames)[None] for c, frames in self._images.items()},
            K.PROPRIO: np.stack(self._proprio)[None],
            **self._calibration,
        }
        if self.depth_cameras:
            batch[K.DEPTH] = {c: np.stack(frames)[None] for c, frames in self._depth.items()}
        return batch


def stack(batches: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Concatenate observation batches (as from `ObservationHistory.batch`) along the batch axis."""
    stacked: dict[str, Any] = {}
    for key, value in batches[0].items():
        if isinstance(value, Mapping):  # camera -> array
            stacked[key] = {c: np.concatenate([b[key][c] for b in batches]) for c in value}
        else:
            stacked[key] = np.concatenate([b[key] for b in batches])
    return stacked
