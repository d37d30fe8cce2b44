"""The scripted Transport expert: a top-down grasp of the object, carried to a random spot on the right."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from cage.sim.experts.base import ScriptedExpert, Waypoint, tool_rotation
from cage.sim.scene import FINGER_CENTRE_Z, FINGER_HALF, MAX_WIDTH

# x_min, x_max, y_min, y_max of the drop point (right half). The choices no camera shows before they are
# made (where to drop, how high to lift, how to turn while carrying) vary little: a policy that sees T_o
# frames cannot tell them apart, and wide ranges make the carry a mixture of motions it averages
# (docs/learning-on-cpu.md).
DROP_REGION = (0.50, 0.56, -0.18, -0.12)
TIP_CLEARANCE = 0.006  # m between the finger tips and the table at the grasp


class TransportExpert(ScriptedExpert):
    """Reach above the object, descend, close, lift, carry, open, retreat.

    Variations per episode: speed, the approach point (offset and height above the object), the grasp
    (offset from the object's centre, yaw error), the lift height and the drop point.
    """

    # 2: the choices no camera shows vary little (DROP_REGION, lift height, carry turn).
    # 3: the block is let go at carrying height, over the drop point. Lowered first, a policy that had
    #    lifted too little pressed it into the table and never opened (docs/learning-on-cpu.md).
    revision = 3

    def plan(self) -> Iterator[Waypoint]:
        env, rng = self.env, self.rng
        position, rotation = env.object_pose("block")
        size = env.object_size("block")
        shape = env.level.objects["block"].shape
        # Align the fingers with a box's faces (its yaw modulo 90 degrees); round objects take any yaw.
        yaw = np.arctan2(rotation[1, 0], rotation[0, 0]) if shape == "box" else 0.0
        yaw = (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4 + rng.normal(0.0, np.deg2rad(3.0))
        grasp_rotation = tool_rotation(yaw)
        open_width = min(MAX_WIDTH, size + float(rng.uniform(0.03, 0.045)))

        approach = position + np.array([*rng.normal(0.0, 0.012, 2), rng.uniform(0.08, 0.13)])
        yield Waypoint(approach, grasp_rotation, open_width)

        position, _ = env.object_pose("block")  # where it is now
        lowest = FINGER_HALF[2] + FINGER_CENTRE_Z + TIP_CLEARANCE  # TCP height with the tips just above
        grasp = position + np.array([*rng.uniform(-0.004, 0.004, 2), rng.uniform(-0.004, 0.004)])
        grasp[2] = max(grasp[2], lowest)
        yield Waypoint(grasp, grasp_rotation, open_width, min_ticks=4)
        yield Waypoint(grasp, grasp_rotation, 0.0, min_ticks=5)  # close
        yield Waypoint(grasp, grasp_rotation, 0.0, min_ticks=2)  # let the grip build up

        lift = grasp + np.array([0.0, 0.0, rng.uniform(0.11, 0.13)])
        yield Waypoint(lift, grasp_rotation, 0.0)
        x_min, x_max, y_min, y_max = DROP_REGION
        drop_xy = np.array([rng.uniform(x_min, x_max), rng.uniform(y_min, y_max)])
        carry_rotation = tool_rotation(yaw + rng.uniform(-0.1, 0.1))
        drop = np.array([*drop_xy, lift[2]])
        yield Waypoint(drop, carry_rotation, 0.0)
        yield Waypoint(drop, carry_rotation, open_width, min_ticks=4)  # release: the block falls 11-13 cm
        yield Waypoint(drop + np.array([0.0, 0.0, 0.05]), carry_rotation, open_width)
