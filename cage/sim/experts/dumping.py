"""The scripted Dumping expert: side grasp of the cup, pour over the bowl by tilting, place on the pad."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from cage.sim.experts.base import ScriptedExpert, Waypoint
from cage.sim.geometry import axis_angle
from cage.sim.scene import CUP_HEIGHT, HOME_ROTATION, MAX_WIDTH

# Side grasp: the tool approaches along base +x, tool x points up, the fingers close along base y.
SIDE_ROTATION = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])  # columns: tool x, y, z
BASE_Z = np.array([0.0, 0.0, 1.0])
# Home (tool z down) and the side grasp are half a turn apart, about the axis (1, 0, -1) / sqrt(2). The
# shorter arc between them flips with the sign of an approach heading of a few degrees that no camera
# shows, and the two arcs swing the fingers 90 degrees apart halfway: the first turn was a coin flip (111
# to 89 over seeds 0-199) that a policy cannot tell before it happens. The turn passes this rotation, a
# quarter turn along the arc that swings the fingers to the bowl's side (+y), the shorter one for the
# headings that clear the bowl. From it, the side grasp at headings of -45 to 45 degrees is 125 to 65
# degrees away: one arc each.
TURN_ROTATION = axis_angle(np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0), np.pi / 2) @ HOME_ROTATION
CORRIDOR_LENGTH = 0.30  # m behind the cup's centre that the gripper's body sweeps on the approach
CORRIDOR_HALF_WIDTH = 0.085  # m: half the palm's length along the fingers, plus a margin
TILT_DEGREES = (125.0, 140.0)  # how far the cup is turned to pour (upright: 0)


class DumpingExpert(ScriptedExpert):
    """Approach the cup from the robot's side, grasp it, tilt it over the bowl, set it upright on the pad.

    The approach comes in along base +x, turned about the vertical just enough that the gripper's body
    stays clear of the bowl; on the way the gripper turns from top-down to the side through one fixed
    rotation. Variations per episode: speed, that heading, approach distance and height, grasp height,
    depth and roll, carry height, the tilt angle and how long the cup is held tilted, the spot on the pad.
    """

    # 2: the first turn passes TURN_ROTATION (it was a coin flip). A narrower pour (carry height, tilt,
    # mouth height, hold) was tried and not kept: docs/learning-on-cpu.md.
    revision = 2

    def plan(self) -> Iterator[Waypoint]:
        env, rng = self.env, self.rng
        cup, _ = env.object_pose("cup")
        bowl, _ = env.object_pose("bowl")
        open_width = min(MAX_WIDTH, env.object_size("cup") + 0.025)
        grasp_height = float(rng.uniform(0.040, 0.050))  # TCP above the cup's bottom
        heading = approach_heading(cup, bowl, env.object_size("bowl") / 2, rng)
        side = axis_angle(BASE_Z, heading) @ SIDE_ROTATION @ axis_angle(BASE_Z, rng.normal(0.0, 0.03))
        forward = side[:, 2]  # the approach direction (tool z)

        approach = cup - rng.uniform(0.12, 0.15) * forward + np.array([0.0, 0.0, grasp_height + 0.06])
        tcp, _ = env.tcp_pose()
        yield Waypoint((tcp + approach) / 2, TURN_ROTATION, open_width)
        yield Waypoint(approach, side, open_width)
        cup, _ = env.object_pose("cup")
        yield Waypoint(cup - 0.12 * forward + np.array([0.0, 0.0, grasp_height]), side, open_width)
        grasp = cup + rng.uniform(-0.004, 0.006) * forward + np.array([0.0, 0.0, grasp_height])
        yield Waypoint(grasp, side, open_width, min_ticks=5)
        yield Waypoint(grasp, side, 0.0, min_ticks=5)  # close
        yield Waypoint(grasp, side, 0.0, min_ticks=3)

        carry_height = float(rng.uniform(0.17, 0.21))
        lift = grasp + np.array([0.0, 0.0, carry_height - grasp[2]])
        yield Waypoint(lift, side, 0.0)

        # Pour: carry the cup upright to the pivot, then turn it about the approach axis (the TCP stays put)
        # until its mouth is over the bowl.
        bowl, _ = env.object_pose("bowl")
        left = np.cross(BASE_Z, forward)
        direction = 1.0 if left @ (bowl - lift) > 0 else -1.0  # +1: tilt towards the left of the approach
        tcp, _ = env.tcp_pose()
        cup, _ = env.object_pose("cup")
        mouth_offset = CUP_HEIGHT - (tcp[2] - cup[2])  # from the TCP to the mouth, along the cup's axis
        tilt = np.deg2rad(rng.uniform(*TILT_DEGREES))
        poured = axis_angle(forward, -direction * tilt) @ side
        axis = poured[:, 0]  # the cup's axis is the tool's x
        mouth = bowl + rng.normal(0.0, 0.006) * left
        mouth[2] = rng.uniform(0.11, 0.13)
        pivot = mouth - mouth_offset * axis
        yield Waypoint(pivot, side, 0.0)
        yield Waypoint(pivot, axis_angle(forward, -direction * tilt / 2) @ side, 0.0, min_ticks=4)
        yield Waypoint(pivot, poured, 0.0, min_ticks=6)
        yield Waypoint(pivot, poured, 0.0, min_ticks=int(rng.integers(12, 18)))  # let the balls run out

        # Upright again, then over the pad and down until the cup stands on it.
        yield Waypoint(pivot, side, 0.0)
        pad, pad_rotation = env.object_pose("pad")
        spot = pad + pad_rotation @ np.array([*rng.uniform(-0.015, 0.015, 2), 0.0])
        tcp, _ = env.tcp_pose()
        cup, _ = env.object_pose("cup")
        hold_height = tcp[2] - cup[2]  # the cup may have slipped in the grasp
        yield Waypoint(np.array([spot[0], spot[1], carry_height]), side, 0.0)
        place = np.array([spot[0], spot[1], hold_height + 0.008])
        yield Waypoint(place, side, 0.0)
        yield Waypoint(place, side, open_width, min_ticks=4)  # release
        retreat = place - 0.12 * forward
        yield Waypoint(retreat, side, open_width)
        yield Waypoint(retreat + np.array([0.0, 0.0, 0.10]), side, open_width)


def approach_heading(
    cup: np.ndarray, bowl: np.ndarray, bowl_radius: float, rng: np.random.Generator
) -> float:
    """Heading (rad about the vertical, 0 = base +x) of a side approach that keeps clear of the bowl.

    The gripper's body reaches CORRIDOR_LENGTH behind the cup's centre along the approach and is about
    CORRIDOR_HALF_WIDTH wide; the heading closest to a small random one whose corridor misses the bowl
    (with its rim) wins, or the one with the most clearance.
    """
    preferred = rng.normal(0.0, np.deg2rad(3.0))
    headings = preferred + np.deg2rad(np.arange(-45.0, 46.0, 5.0))
    headings = headings[np.argsort(np.abs(headings - preferred))]
    clearances = []
    for heading in headings:
        forward = np.array([np.cos(heading), np.sin(heading)])
        along = np.clip((bowl[:2] - cup[:2]) @ -forward, 0.0, CORRIDOR_LENGTH)  # bowl's nearest point on it
        clearance = np.linalg.norm(bowl[:2] - (cup[:2] - along * forward)) - bowl_radius
        if clearance > CORRIDOR_HALF_WIDTH:
            return float(heading)
        clearances.append(clearance)
    return float(headings[int(np.argmax(clearances))])
