"""Dumping: grasp the cup of 10 balls from the side, pour the balls into the bowl, place the cup upright.

Stages (paper, Appendix "Task Details"):

- grasp: the cup is lifted off the table while both fingers hold it (a horizontal grasp);
- pour: at least POUR_THRESHOLD of the balls lie in the bowl (pouring needs a 6-DoF rotation);
- place: the cup stands upright on the cardboard target area, released and at rest.

`info()` reports the ball counts (``balls_in_bowl``, ``balls_in_cup``, ``balls_total``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cage.sim import scene
from cage.sim.tasks.base import LIFT_HEIGHT, Task, TaskSpec

POUR_THRESHOLD = 5  # of scene.NUM_BALLS
UPRIGHT_COS = np.cos(np.deg2rad(15.0))  # the cup's axis within 15 degrees of vertical
BALLS = tuple(f"ball_{i}" for i in range(scene.NUM_BALLS))


class Dumping(Task):
    """The Dumping task on a scene built with ``cup`` (and its balls), ``bowl`` and ``pad``."""

    spec = TaskSpec(
        name="dumping",
        stages=("grasp", "pour", "place"),
        objects=("cup", "bowl", "pad"),
        regions={
            "cup": (0.42, 0.60, -0.08, 0.08),
            "bowl": (0.40, 0.65, 0.15, 0.24),
            "pad": (0.40, 0.65, -0.24, -0.15),
        },
        object_radius={"cup": 0.04, "bowl": 0.11, "pad": 0.10},
        max_steps=300,
        yaw_range={"pad": (-np.pi / 6, np.pi / 6)},
    )
    bodies = ("cup", "bowl", "pad")

    def place(self, name: str, xy: tuple[float, float], yaw: float) -> None:
        self.physics.place(name, xy, yaw, carry=BALLS if name == "cup" else ())

    def start(self) -> None:
        physics = self.physics
        self._rest_height = float(physics.body_pose("cup")[0][2])
        self._cup_geoms = physics.body_geoms("cup")
        self._bowl_rim = self.level.objects["bowl"].size / 2
        self._cup_inner = self.level.objects["cup"].size / 2 - 0.003
        self._pad_half = self.level.objects["pad"].size / 2

    def ball_counts(self) -> tuple[int, int]:
        """Balls in the bowl and balls in the cup."""
        physics = self.physics
        bowl_position, bowl_rotation = physics.body_pose("bowl")
        cup_position, cup_rotation = physics.body_pose("cup")
        in_bowl = in_cup = 0
        for ball in BALLS:
            position = physics.body_pose(ball)[0]
            local = cup_rotation.T @ (position - cup_position)
            if np.hypot(local[0], local[1]) < self._cup_inner and 0.0 < local[2] < scene.CUP_HEIGHT:
                in_cup += 1  # still in the cup, even where the cup itself dips into the bowl
                continue
            local = bowl_rotation.T @ (position - bowl_position)
            if np.hypot(local[0], local[1]) < self._bowl_rim and -0.01 < local[2] < scene.BOWL_HEIGHT + 0.01:
                in_bowl += 1
        return in_bowl, in_cup

    def conditions(self) -> dict[str, bool]:
        physics = self.physics
        cup_position, cup_rotation = physics.body_pose("cup")
        pad_position, pad_rotation = physics.body_pose("pad")
        lifted = cup_position[2] > self._rest_height + LIFT_HEIGHT
        on_pad = pad_rotation.T @ (cup_position - pad_position)
        inside = bool(np.all(np.abs(on_pad[:2]) <= self._pad_half) and on_pad[2] < 0.01)
        upright = cup_rotation[2, 2] > UPRIGHT_COS
        return {
            "grasp": bool(lifted and physics.held(self._cup_geoms)),
            "pour": self.ball_counts()[0] >= POUR_THRESHOLD,
            "place": bool(inside and upright and self.resting("cup")),
        }

    def info(self) -> dict[str, Any]:
        in_bowl, in_cup = self.ball_counts()
        return {"balls_in_bowl": in_bowl, "balls_in_cup": in_cup, "balls_total": scene.NUM_BALLS}
