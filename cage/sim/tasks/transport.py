"""Transport: pick the object lying in the left half of the workspace and drop it in the right half.

Stages (paper, Appendix "Task Details"):

- reach: the TCP is within a few centimetres of the object, above or around it;
- grasp: the object is lifted off the table while both fingers hold it;
- drop: the object is released and rests on the table in the right half of the workspace.

Left is +y in the robot base frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cage.sim.tasks.base import LIFT_HEIGHT, WORKSPACE, Region, Task, TaskSpec, in_region

LEFT_HALF: Region = (0.35, 0.70, 0.05, 0.25)  # where the object starts (its centre)
RIGHT_HALF: Region = (WORKSPACE[0], WORKSPACE[1], WORKSPACE[2], 0.0)  # where it must come to rest
REACH_RADIUS = 0.03  # m, horizontal distance of the TCP from the object's centre
REACH_HEIGHT = (-0.03, 0.06)  # m, TCP height above the object's centre


class Transport(Task):
    """The Transport task on a scene built with a ``block`` (a box, ball or cylinder, per the level)."""

    spec = TaskSpec(
        name="transport",
        stages=("reach", "grasp", "drop"),
        objects=("block",),
        regions={"block": LEFT_HALF},
        object_radius={"block": 0.04},
        max_steps=150,
        yaw_range={"block": (-np.pi / 4, np.pi / 4)},
    )
    bodies = ("block",)

    def start(self) -> None:
        self._rest_height = float(self.physics.body_pose("block")[0][2])
        self._geoms = self.physics.body_geoms("block")

    def conditions(self) -> dict[str, bool]:
        physics = self.physics
        position = physics.body_pose("block")[0]
        tcp = physics.tcp_pose()[0]
        above = tcp[2] - position[2]
        reach = (
            np.hypot(*(tcp[:2] - position[:2])) < REACH_RADIUS and REACH_HEIGHT[0] < above < REACH_HEIGHT[1]
        )
        lifted = position[2] > self._rest_height + LIFT_HEIGHT
        on_table = position[2] < self._rest_height + 0.01
        return {
            "reach": bool(reach),
            "grasp": bool(lifted and physics.held(self._geoms)),
            "drop": bool(on_table and in_region(position[:2], RIGHT_HALF) and self.resting("block")),
        }

    def info(self) -> dict[str, Any]:
        position = self.physics.body_pose("block")[0]
        return {
            "object_xyz": [round(float(v), 4) for v in position],
            "held": self.physics.held(self._geoms),
        }
