"""Scripted experts: plans of waypoints, followed with minimum-jerk profiles through `TabletopEnv.step`.

An expert's `plan` is a generator of `Waypoint` s. The code between two ``yield`` s runs when the previous
waypoint has been reached, so every waypoint is computed from the state at that moment (the object's
pose after the approach, the cup's slip in the grasp, ...). Experts read privileged state
(`TabletopEnv.object_pose`) but act only through absolute target poses and widths, as a policy does.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from cage.sim.env import MAX_STEP_ROTATION, MAX_STEP_TRANSLATION, TabletopEnv
from cage.sim.geometry import axis_angle, matrix_to_quat, pose10, quat_to_matrix, rotation_angle, slerp
from cage.sim.scene import HOME_POSITION, HOME_ROTATION, MAX_WIDTH

# Mean speeds of a segment at speed scale 1; a minimum-jerk profile peaks at 1.875 x the mean, which
# stays under the env's per-tick limits at the largest speed scale.
MEAN_SPEED = 0.15  # m/s
MEAN_ANGULAR_SPEED = 1.0  # rad/s
SPEED_SCALE = (0.8, 1.25)
_PEAK = 1.875
assert SPEED_SCALE[1] * MEAN_SPEED * _PEAK / 10 < MAX_STEP_TRANSLATION
assert SPEED_SCALE[1] * MEAN_ANGULAR_SPEED * _PEAK / 10 < MAX_STEP_ROTATION


@dataclass(frozen=True)
class Waypoint:
    """A target for the end of a segment.

    Attributes:
        position: TCP position (3,).
        rotation: TCP rotation (3, 3).
        width: gripper width command (m).
        min_ticks: shortest duration of the segment (it lasts longer when the motion needs it).
    """

    position: np.ndarray
    rotation: np.ndarray
    width: float
    min_ticks: int = 1


def tool_rotation(yaw: float) -> np.ndarray:
    """Top-down tool rotation (tool z = base -z), turned by ``yaw`` about the vertical."""
    return axis_angle(np.array([0.0, 0.0, 1.0]), yaw) @ HOME_ROTATION


def min_jerk(s: float) -> float:
    """Minimum-jerk progress (0 -> 1) at time fraction ``s`` in [0, 1]."""
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class ScriptedExpert(abc.ABC):
    """Follows the expert's plan tick by tick.

    Args:
        env: the environment (reset before `reset` is called).
        rng: randomness of this episode's variations (speed, approach, grasp offset, ...).

    Attributes:
        revision: raised with every change to the motions the expert demonstrates. Generated shard sets
            record it (`cage.data.sources.sim.generate`), and a study does not reuse a set an older
            expert wrote (`cage.study.runner.ensure_data`).
    """

    revision: ClassVar[int] = 1

    def __init__(self, env: TabletopEnv, rng: np.random.Generator) -> None:
        self.env, self.rng = env, rng
        self.speed = float(rng.uniform(*SPEED_SCALE))
        self._plan: Iterator[Waypoint] | None = None
        self._segment: list[np.ndarray] = []
        self.done = False

    @abc.abstractmethod
    def plan(self) -> Iterator[Waypoint]:
        """The waypoints of one episode, each computed when the previous one has been reached."""

    def reset(self) -> None:
        """Start a new plan from the home pose (call right after `env.reset`)."""
        self._plan = self.plan()
        self._last = Waypoint(np.array(HOME_POSITION), HOME_ROTATION.copy(), MAX_WIDTH)
        self._segment, self.done = [], False

    def act(self) -> np.ndarray:
        """The next action, float32 (10,); the last waypoint is held once the plan is over."""
        if self._plan is None:
            raise RuntimeError("ScriptedExpert.act called before reset()")
        while not self._segment and not self.done:
            waypoint = next(self._plan, None)
            if waypoint is None:
                self.done = True
            else:
                self._segment = self._interpolate(self._last, waypoint)
                self._last = waypoint
        if self._segment:
            return self._segment.pop(0)
        return pose10(self._last.position, self._last.rotation, self._last.width).astype(np.float32)

    def _interpolate(self, start: Waypoint, end: Waypoint) -> list[np.ndarray]:
        distance = float(np.linalg.norm(end.position - start.position))
        angle = rotation_angle(start.rotation, end.rotation)
        seconds = max(distance / MEAN_SPEED, angle / MEAN_ANGULAR_SPEED) / self.speed
        ticks = max(end.min_ticks, math.ceil(seconds * self.env.control_hz))
        q0, q1 = matrix_to_quat(start.rotation), matrix_to_quat(end.rotation)
        actions = []
        for k in range(1, ticks + 1):
            s = min_jerk(k / ticks)
            position = start.position + s * (end.position - start.position)
            rotation = quat_to_matrix(slerp(q0, q1, s))
            width = start.width + s * (end.width - start.width)
            actions.append(pose10(position, rotation, width).astype(np.float32))
        return actions


@dataclass
class Rollout:
    """One expert episode: the observation before each action, the actions, and the outcome.

    Attributes:
        observations: per tick, the env's observation dict (see `TabletopEnv.step`).
        actions: float32 (T, 10) commanded targets.
        stages: stage -> reached, at the end.
        info: `TabletopEnv.task_info` at the end.
        success: every stage reached.
        init: the initial state.
    """

    observations: list[dict]
    actions: np.ndarray
    stages: dict[str, bool]
    info: dict
    success: bool
    init: dict


def run_expert(
    env: TabletopEnv, expert: ScriptedExpert, init: dict | None = None, settle_ticks: int = 5
) -> Rollout:
    """Roll out ``expert`` in ``env`` from ``init`` until its plan ends (plus ``settle_ticks``) or time is up.

    Args:
        env: the environment.
        expert: an expert bound to ``env``.
        init: initial state for `TabletopEnv.reset` (None: random from the env's seed).
        settle_ticks: ticks the final waypoint is held once the plan is over, for objects to come to rest.
    """
    observation = env.reset(init)
    expert.reset()
    observations, actions = [], []
    held = 0
    while env.steps < env.spec.max_steps and held < settle_ticks:
        action = expert.act()
        held += expert.done
        observations.append(observation)
        actions.append(action)
        observation = env.step(action)
    return Rollout(
        observations=observations,
        actions=np.stack(actions),
        stages=env.stages(),
        info=env.task_info(),
        success=env.success,
        init=env.init,
    )
