"""What every task shares: its spec, random initial states, and stage bookkeeping.

A task judges the episode after every control tick. Stages are reached in order and stay reached: a
stage counts only once every stage before it has been reached (the paper reports success per stage).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from cage.sim.levels import Level
from cage.sim.physics import Physics

Region = tuple[float, float, float, float]  # x_min, x_max, y_min, y_max (m), robot base frame
WORKSPACE: Region = (0.30, 0.75, -0.30, 0.30)
LIFT_HEIGHT = 0.03  # m above its resting height: an object this high, held by both fingers, is grasped
REST_SPEED = 0.05  # m/s: slower than this, an object is at rest


@dataclass(frozen=True)
class TaskSpec:
    """The fixed facts of a task, shared with the evaluation side.

    Attributes:
        name: task name.
        stages: stage names, in order.
        objects: objects whose initial pose is randomized.
        regions: object -> (x_min, x_max, y_min, y_max), where its centre may be placed.
        object_radius: object -> clearance radius (m): centres of two objects are at least the sum apart.
        max_steps: control ticks (10 Hz) before an episode is cut.
        yaw_range: object -> (min, max) yaw (rad) of random initial states (0 for round objects).
    """

    name: str
    stages: tuple[str, ...]
    objects: tuple[str, ...]
    regions: dict[str, Region]
    object_radius: dict[str, float]
    max_steps: int
    yaw_range: dict[str, tuple[float, float]] = field(default_factory=dict)


def sample_init(spec: TaskSpec, rng: np.random.Generator, max_tries: int = 1000) -> dict[str, Any]:
    """A random initial state: every object uniform in its region, clear of the others.

    Returns:
        ``{"objects": {name: {"xy": (x, y), "yaw": rad}}}``, the format of `TabletopEnv.reset`.
    """
    for _ in range(max_tries):
        placed: dict[str, dict[str, Any]] = {}
        for name in spec.objects:
            x_min, x_max, y_min, y_max = spec.regions[name]
            xy = (float(rng.uniform(x_min, x_max)), float(rng.uniform(y_min, y_max)))
            yaw = float(rng.uniform(*spec.yaw_range.get(name, (0.0, 0.0))))
            placed[name] = {"xy": xy, "yaw": yaw}
        if not overlaps(spec, placed):
            return {"objects": placed}
    raise RuntimeError(f"{spec.name}: no non-overlapping placement found in {max_tries} tries")


def overlaps(spec: TaskSpec, objects: dict[str, dict[str, Any]]) -> list[tuple[str, str]]:
    """Pairs of objects closer than their clearance radii allow."""
    names = list(objects)
    return [
        (a, b)
        for i, a in enumerate(names)
        for b in names[i + 1 :]
        if np.hypot(*np.subtract(objects[a]["xy"], objects[b]["xy"]))
        < spec.object_radius[a] + spec.object_radius[b]
    ]


def in_region(xy: np.ndarray, region: Region) -> bool:
    """Whether the point ``xy`` (2,) lies inside ``region``."""
    return bool(region[0] <= xy[0] <= region[1] and region[2] <= xy[1] <= region[3])


class Task(abc.ABC):
    """One task on one scene: places its objects and judges the stages after every tick.

    Args:
        physics: the scene (built with `bodies`).
        level: the level the scene was built from (object sizes).
    """

    spec: ClassVar[TaskSpec]
    bodies: ClassVar[tuple[str, ...]]  # scene objects to build (see `scene.build_mjcf`)

    def __init__(self, physics: Physics, level: Level) -> None:
        self.physics, self.level = physics, level
        self._reached = dict.fromkeys(self.spec.stages, False)

    def reset(self, init: dict[str, Any]) -> None:
        """Place the objects as ``init`` says (already checked) and forget the stages reached."""
        for name, pose in init["objects"].items():
            self.place(name, pose["xy"], pose["yaw"])
        self._reached = dict.fromkeys(self.spec.stages, False)

    def place(self, name: str, xy: tuple[float, float], yaw: float) -> None:
        """Put one object at its initial pose (subclasses add what moves with it)."""
        self.physics.place(name, xy, yaw)

    @abc.abstractmethod
    def start(self) -> None:
        """Called once the scene has settled, before the first tick: record resting heights and the like."""

    def update(self) -> None:
        """Judge the current state after a tick and latch the stages reached, in order."""
        conditions = self.conditions()
        for stage in self.spec.stages:
            if not self._reached[stage]:
                if not conditions[stage]:
                    break
                self._reached[stage] = True

    def stages(self) -> dict[str, bool]:
        """Stage -> reached so far, in spec order."""
        return dict(self._reached)

    @property
    def success(self) -> bool:
        """Every stage reached."""
        return all(self._reached.values())

    @abc.abstractmethod
    def conditions(self) -> dict[str, bool]:
        """Stage -> whether its condition holds in the current state (regardless of order)."""

    @abc.abstractmethod
    def info(self) -> dict[str, Any]:
        """Task extras for reports (JSON-serializable)."""

    # ------------------------------------------------------------------------------------------- helpers

    def resting(self, name: str) -> bool:
        """Object ``name`` at rest and touched by no part of the gripper."""
        physics = self.physics
        slow = np.linalg.norm(physics.body_velocity(name)) < REST_SPEED
        return bool(slow and not physics.touching(physics.gripper_geoms, physics.body_geoms(name)))
