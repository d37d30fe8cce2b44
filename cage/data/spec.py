"""What a policy consumes. Each policy declares one; the data module serves exactly that."""

from __future__ import annotations

from dataclasses import dataclass
from typing import get_args

from cage.data.actions import REPRESENTATIONS, Representation
from cage.data.augment import FrameResize


@dataclass(frozen=True)
class DataSpec:
    """The observation and action layout a policy trains on.

    Args:
        cameras: camera names, in the order the policy encodes them.
        obs_horizon: T_o, observation frames per sample (the last one is "now").
        action_horizon: T_a, future action steps per sample, starting at "now".
        image_size: side of the square crop fed to the encoder.
        resize_size: frames are centre-cropped to a square and resized to this side before cropping
            ``image_size`` (CAGE: 256 -> 224, i.e. 224 / 0.875).
        action_representation: "relative" to the TCP pose at the last observation, "absolute", or
            "relative_normalized" (the official code's, for imported policies: `ActionCodec`).
        depth_cameras: cameras whose depth (with intrinsics / extrinsics) the policy needs.
        proprio: whether the policy reads proprioception (the data always serves it: the relative
            representation and the reference pose are computed from it).
        action_frame: None for poses (proprio, actions, reference pose) in the robot base frame, or the
            name of a fixed camera: poses are then served in that camera's frame, through each episode's
            camera-to-base extrinsics (RISE's absolute actions in the camera frame).
        frame_resize: how raw frames of any aspect become the ``image_size`` crop at inference
            (`eval_transform`): "square_first", the training geometry, or "shorter_side", the official
            CAGE inference's (for imported checkpoints).
    """

    cameras: tuple[str, ...]
    obs_horizon: int
    action_horizon: int
    image_size: int = 224
    resize_size: int = 256
    action_representation: Representation = "relative"
    depth_cameras: tuple[str, ...] = ()
    proprio: bool = True
    action_frame: str | None = None
    frame_resize: FrameResize = "square_first"

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError(f"DataSpec needs at least one camera, got {self.cameras=}")
        if self.obs_horizon < 1 or self.action_horizon < 1:
            raise ValueError(f"horizons must be >= 1, got {self.obs_horizon=} {self.action_horizon=}")
        if self.resize_size < self.image_size:
            raise ValueError(f"resize_size must be >= image_size, got {self.resize_size=} {self.image_size=}")
        if self.action_representation not in REPRESENTATIONS:
            raise ValueError(f"unknown {self.action_representation=}; expected one of {REPRESENTATIONS}")
        if self.frame_resize not in get_args(FrameResize):
            raise ValueError(f"unknown {self.frame_resize=}; expected one of {get_args(FrameResize)}")
        if self.action_frame is not None and not (isinstance(self.action_frame, str) and self.action_frame):
            raise ValueError(f"action_frame must be None or a camera name, got {self.action_frame=}")
