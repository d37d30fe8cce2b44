"""TabletopEnv: one task at one generalization level, stepped at 10 Hz with CAGE's action space.

The API is the contract with the evaluation side (docs/sim-contract.md)::

    env = TabletopEnv("transport", level=load_levels()["L0"], image_size=224, seed=0)
    obs = env.reset()                 # or reset(init={"objects": {"block": {"xy": (x, y), "yaw": 0.0}}})
    obs = env.step(action)            # float (10,): TCP target xyz + rot6d + width, robot base frame
    env.stages(); env.task_info(); env.success; env.camera_params(); env.close()

An action is an absolute target; the env clips it to a safety box around the workspace and limits how
far the target may move in one tick (`MAX_STEP_TRANSLATION`, `MAX_STEP_ROTATION`), as a robot's
controller would. Besides the contract, experts read the privileged state (`object_pose`, `object_size`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cage.sim.geometry import (
    homogeneous,
    matrix_to_quat,
    matrix_to_rot6d,
    pinhole_intrinsics,
    quat_to_matrix,
    rot6d_to_matrix,
    rotation_angle,
    slerp,
)
from cage.sim.levels import Level, load_levels
from cage.sim.physics import CONTROL_HZ, Physics
from cage.sim.render import OffscreenRenderer
from cage.sim.tasks import TaskSpec, sample_init, task_class

CAMERAS = ("fixed", "in_hand")
CONTROL_BOX = ((0.15, 0.85), (-0.45, 0.45), (0.0, 0.45))  # m: commanded TCP positions are clipped to it
MAX_STEP_TRANSLATION = 0.05  # m per tick (0.5 m/s)
MAX_STEP_ROTATION = 0.6  # rad per tick
SETTLE_SECONDS = 0.3  # objects come to rest after a reset, before the first observation
DEPTH_MAX_MM = np.iinfo(np.uint16).max
_OPENCV_FROM_MUJOCO = np.diag([1.0, -1.0, -1.0])  # camera axes: y down, z forward instead of y up, -z


class TabletopEnv:
    """A task of the tabletop benchmark at one level.

    Args:
        task: a name of `cage.sim.TASKS`.
        level: the scene's appearance; a `Level`, a level name of the built-in levels, or None for L0.
        image_size: side of the square RGB and depth images.
        seed: seed of the random initial states drawn by `reset(init=None)`.
    """

    def __init__(
        self, task: str, level: Level | str | None = None, image_size: int = 224, seed: int = 0
    ) -> None:
        if image_size < 16:
            raise ValueError(f"image_size must be >= 16 pixels, got {image_size=}")
        if level is None or isinstance(level, str):
            levels = load_levels("default")
            name = level or "L0"
            if name not in levels:
                raise ValueError(f"unknown level {name!r}; built-in levels: {', '.join(levels)}")
            level = levels[name]
        self.level, self.image_size = level, image_size
        task_cls = task_class(task)
        self.spec: TaskSpec = task_cls.spec
        self.physics = Physics(task_cls.bodies, level, image_size)
        self.task = task_cls(self.physics, level)
        self._rng = np.random.default_rng(seed)
        self._renderer = OffscreenRenderer(self.physics.model, image_size)
        self._camera_ids = {camera: self.physics.camera(camera) for camera in CAMERAS}
        self.init: dict[str, Any] | None = None  # the initial state of the current episode
        self.steps = 0

    # ------------------------------------------------------------------------------------------- episode

    def reset(self, init: dict[str, Any] | None = None) -> dict[str, Any]:
        """Start an episode: objects at ``init`` (or random, from the env's seed), gripper open at home.

        Args:
            init: ``{"objects": {name: {"xy": (x, y), "yaw": rad}}}`` for every name of ``spec.objects``.

        Returns:
            The first observation (see `step`).
        """
        init = sample_init(self.spec, self._rng) if init is None else self._checked(init)
        self.physics.reset()
        self.task.reset(init)
        self.physics.settle(SETTLE_SECONDS)
        self.task.start()
        self.steps = 0
        self.init = init
        return self._observe()

    def step(self, action: np.ndarray) -> dict[str, Any]:
        """Command one control tick (1 / CONTROL_HZ s).

        Args:
            action: float (10,): target TCP xyz (m) + rot6d (first two rows of R) + gripper width (m).

        Returns:
            ``{"images": {"fixed": uint8 (H, W, 3), "in_hand": uint8 (H, W, 3)},
            "depth": {"fixed": uint16 (H, W) mm}, "proprio": float32 (10,)}`` (measured TCP pose + width).
        """
        if self.init is None:
            raise RuntimeError("TabletopEnv.step called before reset()")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (10,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be a finite float array of shape (10,), got {action!r}")
        position, rotation = self._limited(action[:3], rot6d_to_matrix(action[3:9]))
        self.physics.step(position, rotation, float(action[9]))
        self.task.update()
        self.steps += 1
        return self._observe()

    def stages(self) -> dict[str, bool]:
        """Stage -> reached so far in this episode, in ``spec.stages`` order."""
        return self.task.stages()

    def task_info(self) -> dict[str, Any]:
        """Task extras, e.g. ``{"balls_in_bowl": 7, "balls_in_cup": 1, "balls_total": 10}``."""
        return self.task.info()

    @property
    def success(self) -> bool:
        """Every stage reached."""
        return self.task.success

    def camera_params(self) -> dict[str, dict[str, np.ndarray]]:
        """``{"fixed": {"intrinsics": (3, 3), "extrinsics": (4, 4)}}``: pinhole matrix, camera-to-base.

        The camera frame is OpenCV's: x right, y down, z along the optical axis (depth is along z).
        """
        data, camera = self.physics.data, self._camera_ids["fixed"]
        rotation = data.cam_xmat[camera].reshape(3, 3) @ _OPENCV_FROM_MUJOCO
        fovy = float(self.physics.model.cam_fovy[camera])
        return {
            "fixed": {
                "intrinsics": pinhole_intrinsics(self.image_size, fovy),
                "extrinsics": homogeneous(rotation, data.cam_xpos[camera].copy()),
            }
        }

    def close(self) -> None:
        """Free the renderer (idempotent)."""
        self._renderer.close()

    def __enter__(self) -> TabletopEnv:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --------------------------------------------------------------------------------- privileged state

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured TCP position (3,) and rotation (3, 3)."""
        return self.physics.tcp_pose()

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and rotation (3, 3) of object ``name`` (for scripted experts)."""
        return self.physics.body_pose(name)

    def object_size(self, name: str) -> float:
        """Size of object ``name`` at this level (edge or diameter, m)."""
        return self.level.objects[name].size

    def target_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The commanded TCP target after the last tick's clipping: position (3,), rotation (3, 3)."""
        return self.physics.target_pose()

    @property
    def control_hz(self) -> float:
        """Control ticks per second."""
        return CONTROL_HZ

    # ------------------------------------------------------------------------------------------- internals

    def _checked(self, init: dict[str, Any]) -> dict[str, Any]:
        objects = init.get("objects") if isinstance(init, dict) else None
        if not isinstance(objects, dict) or set(objects) != set(self.spec.objects):
            got = sorted(objects) if isinstance(objects, dict) else init
            raise ValueError(
                f"init must be {{'objects': {{name: {{'xy': (x, y), 'yaw': rad}}}}}} for exactly "
                f"{list(self.spec.objects)} ({self.spec.name}), got {got}"
            )
        checked = {}
        for name, pose in objects.items():
            try:
                xy, yaw = tuple(float(v) for v in pose["xy"]), float(pose.get("yaw", 0.0))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(
                    f"init['objects'][{name!r}] = {pose!r}: needs 'xy': (x, y), 'yaw': rad"
                ) from exc
            if len(xy) != 2:
                raise ValueError(f"init['objects'][{name!r}]['xy'] = {pose['xy']!r}: needs two values")
            checked[name] = {"xy": xy, "yaw": yaw}
        return {"objects": checked}

    def _limited(self, position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The commanded pose, clipped to CONTROL_BOX and to the per-tick motion limits."""
        low, high = np.array(CONTROL_BOX).T
        position = np.clip(position, low, high)
        last_position, last_rotation = self.physics.target_pose()
        move = position - last_position
        distance = np.linalg.norm(move)
        if distance > MAX_STEP_TRANSLATION:
            position = last_position + move * (MAX_STEP_TRANSLATION / distance)
        angle = rotation_angle(last_rotation, rotation)
        if angle > MAX_STEP_ROTATION:
            quat = slerp(matrix_to_quat(last_rotation), matrix_to_quat(rotation), MAX_STEP_ROTATION / angle)
            rotation = quat_to_matrix(quat)
        return position, rotation

    def _observe(self) -> dict[str, Any]:
        physics, render = self.physics, self._renderer
        fixed_rgb, fixed_depth = render.render(physics.data, self._camera_ids["fixed"], depth=True)
        in_hand_rgb = render.render(physics.data, self._camera_ids["in_hand"])
        depth_mm = np.clip(np.round(fixed_depth * 1000.0), 0, DEPTH_MAX_MM).astype(np.uint16)
        position, rotation = physics.tcp_pose()
        proprio = np.concatenate([position, matrix_to_rot6d(rotation), [physics.width()]]).astype(np.float32)
        return {
            "images": {"fixed": fixed_rgb, "in_hand": in_hand_rgb},
            "depth": {"fixed": depth_mm},
            "proprio": proprio,
        }
