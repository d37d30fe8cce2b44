"""What the runtime needs of the hardware, and the simulator behind the same protocols.

An adapter for a real arm is a thin class against these protocols, written with the vendor's SDK; cage
depends on none. For a pose-streaming arm API (Flexiv RDK, UR RTDE and the like)::

    class StreamingArm:  # a Robot
        def __init__(self, client):  # the SDK's connection, set to Cartesian pose streaming
            self.client = client
        def tcp_pose(self):  # (9,) xyz (m) + rot6d (first two rows of R), robot base frame
            xyz, quaternion = self.client.read_tcp()
            return np.concatenate([xyz, quaternion_to_matrix(quaternion)[:2].reshape(-1)])
        def move_to(self, pose):  # returns at once; the arm's controller tracks the target
            self.client.stream_tcp_target(pose[:3], rot6d_to_matrix(pose[3:9]))
        def hold(self):
            self.client.stream_tcp_target(*self.client.read_tcp_as_matrix())
        def stop(self):
            self.client.stop_streaming()

The frames of a `Camera` are the newest the device has (a camera thread keeps them fresh); the runtime
never waits on one for longer than a read. A policy that reads depth (RISE-lite) needs a `DepthCamera`
for each of its ``data_spec.depth_cameras``: depth aligned to the RGB frame, and the camera's calibration.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from cage import constants as K


class Robot(Protocol):
    """An arm driven by Cartesian TCP targets in its base frame."""

    def tcp_pose(self) -> np.ndarray:
        """(9,) measured TCP xyz (m) and rot6d (first two rows of the rotation matrix)."""
        ...

    def move_to(self, pose: np.ndarray) -> None:
        """Stream a (9,) target pose; returns at once."""
        ...

    def hold(self) -> None:
        """Keep the current pose (a late prediction, a stop)."""
        ...

    def stop(self) -> None:
        """End the session: stop streaming, release control."""
        ...


class Gripper(Protocol):
    """A parallel gripper driven by its opening width."""

    def width(self) -> float:
        """Measured opening, metres."""
        ...

    def move_to(self, width: float) -> None:
        """Command an opening in metres; returns at once."""
        ...

    def stop(self) -> None: ...


class Camera(Protocol):
    """An RGB camera."""

    def read(self) -> np.ndarray:
        """The newest frame, uint8 (H, W, 3) RGB."""
        ...


class DepthCamera(Camera, Protocol):
    """An RGB-D camera, its depth aligned to its RGB frame."""

    def read_depth(self) -> np.ndarray:
        """The depth of the newest frame, uint16 (H, W) millimetres (0: no reading)."""
        ...

    def calibration(self) -> dict[str, np.ndarray]:
        """The pinhole matrix of the depth frame and the camera-to-base pose:
        ``{"intrinsics": (3, 3), "extrinsics": (4, 4)}``."""
        ...


class SimRig:
    """`cage.sim`'s TabletopEnv as a `Robot`, a `Gripper` and a `Camera` per rendered camera.

    The simulator advances one control tick when the arm is commanded (`move_to` or `hold`), with the
    gripper's last commanded width; the runtime commands the gripper first, then the arm, once a tick.

    Args:
        task: the simulator task.
        level: a level of the levels file (default: the training scene, L0).
        image_size: side of the rendered frames.
        seed: the environment's seed (object positions when ``init`` is None).
        init: initial object poses (``{"objects": {name: {"xy": ..., "yaw": ...}}}``).
        jpeg_quality: pass frames through the training data's JPEG codec, as `cage evaluate` does.
    """

    def __init__(
        self,
        task: str,
        level: str = "L0",
        image_size: int = 128,
        seed: int = 0,
        init: dict | None = None,
        jpeg_quality: int | None = None,
    ) -> None:
        from cage.evaluation.closed_loop import select_levels
        from cage.evaluation.recorded import RecordedFrames
        from cage.sim import TabletopEnv, load_levels

        # A level the file lacks is one error listing those it defines, as `cage evaluate --level_names`.
        scene = select_levels(load_levels("default"), [level], source="default")[level]
        env = TabletopEnv(task=task, level=scene, image_size=image_size, seed=seed)
        self.env = env if jpeg_quality is None else RecordedFrames(env, jpeg_quality)
        self.obs = self.env.reset(init)
        self.robot, self.gripper = _SimArm(self), _SimGripper(self)
        self.cameras = {name: _SimCamera(self, name) for name in self.obs["images"]}
        self._width = float(self.obs["proprio"][9])

    def step(self, pose: np.ndarray) -> None:
        self.obs = self.env.step(np.concatenate([np.asarray(pose, np.float64)[:9], [self._width]]))

    def stages(self) -> dict[str, bool]:
        return self.env.stages()

    def close(self) -> None:
        self.env.close()


class _SimArm:
    def __init__(self, rig: SimRig) -> None:
        self.rig = rig
        self.stopped = False

    def tcp_pose(self) -> np.ndarray:
        return np.array(self.rig.obs["proprio"][:9], dtype=np.float64)

    def move_to(self, pose: np.ndarray) -> None:
        self.rig.step(pose)

    def hold(self) -> None:
        self.rig.step(self.tcp_pose())

    def stop(self) -> None:
        self.stopped = True


class _SimGripper:
    def __init__(self, rig: SimRig) -> None:
        self.rig = rig

    def width(self) -> float:
        return float(self.rig.obs["proprio"][9])

    def move_to(self, width: float) -> None:
        self.rig._width = float(width)

    def stop(self) -> None:
        pass


class _SimCamera:
    def __init__(self, rig: SimRig, name: str) -> None:
        self.rig, self.name = rig, name

    def read(self) -> np.ndarray:
        return self.rig.obs["images"][self.name]

    def read_depth(self) -> np.ndarray:
        depth = self.rig.obs.get("depth", {})
        if self.name not in depth:
            raise KeyError(f"the simulator renders depth for {sorted(depth)} only, not for {self.name!r}")
        return depth[self.name]

    def calibration(self) -> dict[str, np.ndarray]:
        return self.rig.env.camera_params()[self.name]


def observe(
    robot: Robot, gripper: Gripper, cameras: dict[str, Camera], depth_cameras: Sequence[str] = ()
) -> dict[str, Any]:
    """One observation as `cage.evaluation.control.ObservationHistory` takes it (the depth of
    ``depth_cameras``, `DepthCamera` s, too)."""
    proprio = np.concatenate([robot.tcp_pose(), [gripper.width()]]).astype(np.float32)
    obs = {K.IMAGES: {name: camera.read() for name, camera in cameras.items()}, K.PROPRIO: proprio}
    if depth_cameras:
        obs[K.DEPTH] = {name: cameras[name].read_depth() for name in depth_cameras}
    return obs
