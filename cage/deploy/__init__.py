"""Deployment on a robot: `cage deploy`.

- `cage.deploy.hardware`: the `Robot`, `Gripper`, `Camera` and `DepthCamera` protocols an adapter for real
  hardware implements, and `SimRig`, the simulator behind the same protocols (tests, ``cage deploy --robot
  sim``).
- `cage.deploy.runtime`: the control loop at a fixed rate, the temporal ensemble and post-processing of
  `cage evaluate`, the safety rules and the latency log;
- `cage.deploy.inference_process`: the policy in a process of its own (`InferenceProcess`), fed and read
  without blocking the loop.
"""

from cage.deploy.hardware import Camera, DepthCamera, Gripper, Robot, SimRig
from cage.deploy.inference_process import InferenceError, InferenceProcess
from cage.deploy.runtime import DeployConfig, DeployLog, run_loop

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
