"""Deployment on a robot: `cage deploy`.

- `cage.deploy.hardware`: the `Robot`, `Gripper`, `Camera` and `DepthCamera` protocols an adapter for real
  hardware implements, and `SimRig`, the simulator behind the same protocols (tests, ``cage deploy --robot
  sim``).
- `cage.deploy.runtime`: the control loop at a fixed rate with the policy in its own process
  (`InferenceProcess`), the temporal ensemble and post-processing of `cage evaluate`, the safety rules and
  the latency log.
"""

from cage.deploy.hardware import Camera, DepthCamera, Gripper, Robot, SimRig
from cage.deploy.runtime import DeployConfig, DeployLog, InferenceError, InferenceProcess, run_loop

__all__ = [
    "Camera",
    "DeployConfig",
    "DeployLog",
    "DepthCamera",
    "Gripper",
    "InferenceError",
    "InferenceProcess",
    "Robot",
    "SimRig",
    "run_loop",
]
