"""The tabletop scene as MJCF: table, floating parallel-jaw gripper, cameras, lights and task objects.

Frames: the robot base frame is the world frame, x forward (away from the robot), y left, z up, origin at
the robot base on the table edge; the table top is the plane z = 0. The gripper's body frame is the tool
frame, origin at the TCP (between the finger pads): z is the approach direction, the fingers close along
y. A mocap body carries the commanded TCP pose and a weld pulls the gripper to it; two position-controlled
slide joints move the fingers. Everything is built from the templates below and one `Level`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cage.sim import textures
from cage.sim.geometry import axis_angle, look_at, matrix_to_quat, mujoco_xyaxes
from cage.sim.levels import Level, ObjectStyle

TIMESTEP = 0.002  # s, physics step
MAX_WIDTH = 0.10  # m, gripper opening
FINGER_HALF = (0.010, 0.006, 0.030)  # finger box half extents along tool x, y, z
FINGER_CENTRE_Z = -0.015  # fingers span tool z in [-0.045, 0.015]: the tips pass the TCP by 1.5 cm
PALM_HALF = (0.022, 0.068, 0.012)
# The fingers' travel limits as stiff as the solver allows (a time constant of two physics steps). With
# MuJoCo's soft defaults (0.02 s), a gripper pressed onto the table or into the cup and moved on dragged
# its fingers up to 15 cm off the palm, and a cup hooked on a finger pushed into its wall counted as
# grasped. The experts' demonstrations never touch the limits: they are the same either way.
FINGER_LIMIT_SOLREF = (2 * TIMESTEP, 1.0)  # time constant, damping ratio
FINGER_LIMIT_SOLIMP = (0.99, 0.999, 0.001)
IN_HAND_FOVY = 75.0  # deg
IN_HAND_POSITION = (0.07, 0.0, -0.085)  # tool frame: beside and behind the palm
IN_HAND_LOOKAT = (0.0, 0.0, 0.12)  # tool frame: ahead of the finger tips
HOME_POSITION = (0.45, 0.0, 0.30)
HOME_ROTATION = np.diag([-1.0, 1.0, -1.0])  # tool z down, tool y = base y (fingers close along base y)
HOME_QUAT = matrix_to_quat(HOME_ROTATION)
NUM_BALLS = 10
CUP_HEIGHT = 0.09
BOTTOM_THICKNESS = 0.006  # of the cup and the bowl
BOWL_HEIGHT = 0.055
CUP_WALLS, BOWL_WALLS = 16, 20  # wall segments of the hollow cup and bowl
CUP_START = (0.5, -0.05, 0.0)  # where the cup and its balls are built; a reset moves them together
_Y, _Z = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])


def build_mjcf(objects: Sequence[str], level: Level, image_size: int) -> str:
    """The whole scene for a task whose objects are ``objects`` (names of `Level.objects`).

    Args:
        objects: object bodies to add: any of ``block``, ``cup`` (with its balls), ``bowl``, ``pad``.
        level: appearance (table texture, object styles, fixed camera, lights).
        image_size: side of the rendered images (sets the offscreen buffer).
    """
    light, camera = level.lighting, level.camera
    bodies = "\n".join(_OBJECT_BUILDERS[name](level.objects) for name in objects)
    rotation = look_at(camera.position, camera.lookat)
    direction = np.asarray(light.direction, dtype=np.float64)
    direction /= np.linalg.norm(direction)
    colours = {name: " ".join(f"{c:.4f}" for c in style.rgba) for name, style in level.objects.items()}
    repeat = 1.0 / textures.TILE_METRES
    return f"""
<mujoco model="cage_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="10"/>
    <map znear="0.01" zfar="30"/>
    <headlight ambient="{light.ambient} {light.ambient} {light.ambient}"
               diffuse="{0.3 * light.diffuse} {0.3 * light.diffuse} {0.3 * light.diffuse}" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="table" type="2d" builtin="flat" width="{textures.SIZE}" height="{textures.SIZE}"
             rgb1="1 1 1"/>
    <material name="table" texture="table" texrepeat="{repeat} {repeat}" texuniform="true" specular="0.1"/>
    <material name="gripper" rgba="0.22 0.23 0.26 1" specular="0.3"/>
    <material name="pads" rgba="0.08 0.08 0.08 1"/>
    {"".join(f'<material name="{n}" rgba="{c}" specular="0.2"/>' for n, c in colours.items())}
  </asset>
  <default>
    <!-- Collision bits: the table is 1, walls that must not rub on it are 2, everything else 1 + 2. -->
    <geom friction="1.0 0.005 0.0001" solref="0.005 1" contype="3" conaffinity="3"/>
    <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="clear_of_table"><geom contype="2" conaffinity="2"/></default>
  </default>
  <worldbody>
    <light name="sun" directional="true" castshadow="false" pos="0 0 2"
           dir="{direction[0]:.4f} {direction[1]:.4f} {direction[2]:.4f}"
           diffuse="{light.diffuse} {light.diffuse} {light.diffuse}" specular="0.1 0.1 0.1"/>
    <geom name="table" type="box" pos="0.45 0 -0.02" size="1.0 1.0 0.02" material="table" contype="1"
          conaffinity="1"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="4 4 0.1" rgba="0.32 0.32 0.34 1" contype="1"
          conaffinity="1"/>
    <geom name="backdrop" type="box" pos="1.9 0 0.5" size="0.01 2.0 1.3" rgba="0.62 0.63 0.66 1"
          class="visual"/>
    <geom name="robot_base" type="cylinder" pos="0 0 0.06" size="0.07 0.06" material="gripper"
          class="visual"/>
    <camera name="fixed" pos="{_vec(camera.position)}" xyaxes="{mujoco_xyaxes(rotation)}"
            fovy="{camera.fovy}"/>
    <body name="target" mocap="true" pos="{_vec(HOME_POSITION)}" quat="{_vec(HOME_QUAT)}"/>
    {_gripper_xml()}
    {bodies}
  </worldbody>
  <equality>
    <weld name="grip" body1="target" body2="gripper" relpose="0 0 0 1 0 0 0" solref="0.01 1"
          solimp="0.95 0.99 0.001"/>
  </equality>
  <contact>
    <exclude body1="gripper" body2="finger_left"/>
    <exclude body1="gripper" body2="finger_right"/>
  </contact>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="800" kv="12" ctrlrange="0 {MAX_WIDTH / 2}"
              forcerange="-40 40"/>
    <position name="finger_right" joint="finger_right" kp="800" kv="12" ctrlrange="0 {MAX_WIDTH / 2}"
              forcerange="-40 40"/>
  </actuator>
</mujoco>
"""


def _vec(values: Sequence[float]) -> str:
    return " ".join(f"{v:.6f}" for v in values)


def _gripper_xml() -> str:
    """The floating gripper: palm, wrist, two sliding fingers, TCP site and in-hand camera."""
    fx, fy, fz = FINGER_HALF
    camera = look_at(IN_HAND_POSITION, IN_HAND_LOOKAT, up=(1.0, 0.0, 0.0))
    fingers = "".join(
        f"""
      <body name="finger_{side}" gravcomp="1">
        <joint name="finger_{side}" type="slide" axis="0 {sign} 0" range="0 {MAX_WIDTH / 2}" damping="2"
               armature="0.01" solreflimit="{_vec(FINGER_LIMIT_SOLREF)}"
               solimplimit="{_vec(FINGER_LIMIT_SOLIMP)}"/>
        <geom name="finger_{side}" type="box" pos="0 {sign * fy} {FINGER_CENTRE_Z}" size="{fx} {fy} {fz}"
              material="pads" mass="0.05" friction="1.5 0.02 0.0005" condim="4"/>
      </body>"""
        for side, sign in (("left", 1), ("right", -1))
    )
    palm_z = FINGER_CENTRE_Z - fz - PALM_HALF[2]
    return f"""
    <body name="gripper" pos="{_vec(HOME_POSITION)}" quat="{_vec(HOME_QUAT)}" gravcomp="1">
      <freejoint name="gripper"/>
      <site name="tcp" size="0.004" rgba="1 0 0 0" group="3"/>
      <geom name="palm" type="box" pos="0 0 {palm_z}" size="{_vec(PALM_HALF)}" material="gripper" mass="0.3"/>
      <geom name="wrist" type="cylinder" pos="0 0 {palm_z - 0.05}" size="0.032 0.038" material="gripper"
            mass="0.2"/>
      <camera name="in_hand" pos="{_vec(IN_HAND_POSITION)}" xyaxes="{mujoco_xyaxes(camera)}"
              fovy="{IN_HAND_FOVY}"/>{fingers}
    </body>"""


def _block(styles: dict[str, ObjectStyle]) -> str:
    """The transport object: a box, a sphere or an upright cylinder of `size` (edge or diameter)."""
    style = styles["block"]
    half = style.size / 2
    geom = {
        "box": f'type="box" size="{half} {half} {half}"',
        "sphere": f'type="sphere" size="{half}" condim="6" friction="1.0 0.005 0.002"',
        "cylinder": f'type="cylinder" size="{half} {half}"',
    }[style.shape]
    return f"""
    <body name="block" pos="0.5 0.15 {half}">
      <freejoint name="block"/>
      <geom name="block" {geom} material="block" mass="0.08"/>
    </body>"""


def _ring(
    name: str, count: int, radius: float, bottom: float, top: float, thickness: float, tilt: float
) -> str:
    """``count`` wall boxes around the z axis from z = ``bottom`` to ``top``, leaning out by ``tilt`` rad.

    ``radius`` is the inner radius at ``bottom``; the walls take material ``name`` and the body's class.
    """
    height = top - bottom
    mean_radius = radius + np.tan(tilt) * height / 2 + thickness / 2
    half_width = 1.08 * np.pi * (mean_radius + thickness / 2) / count  # a little overlap: no gaps
    half_height = height / 2 / np.cos(tilt)
    walls = []
    for i in range(count):
        angle = 2 * np.pi * i / count
        centre = mean_radius * np.array([np.cos(angle), np.sin(angle)])
        # Turn the box about z to face the axis, then about its own tangent (y) to lean outwards.
        quat = matrix_to_quat(axis_angle(_Z, angle) @ axis_angle(_Y, -tilt))
        walls.append(
            f'<geom name="{name}_wall_{i:02d}" type="box" size="{thickness / 2} {half_width:.5f} '
            f'{half_height:.5f}" pos="{centre[0]:.5f} {centre[1]:.5f} {bottom + height / 2:.5f}" '
            f'quat="{_vec(quat)}" material="{name}"/>'
        )
    return "\n      ".join(walls)


def _cup(styles: dict[str, ObjectStyle]) -> str:
    """The hollow cup (open top, `size` = outer diameter) holding NUM_BALLS balls in layers of four."""
    radius, wall = styles["cup"].size / 2, 0.003
    ball = styles["ball"].size / 2
    balls = []
    for i in range(NUM_BALLS):  # the first physics steps of an episode let them settle
        layer, slot = divmod(i, 4)
        ring = 1.1 * ball / np.sin(np.pi / 4)  # neighbours in a layer do not overlap
        angle = np.pi / 2 * slot + np.pi / 4 * layer
        offset = (ring * np.cos(angle), ring * np.sin(angle), BOTTOM_THICKNESS + ball + 2.2 * ball * layer)
        balls.append(
            f"""
    <body name="ball_{i}" pos="{_vec(np.add(CUP_START, offset))}">
      <freejoint name="ball_{i}"/>
      <geom name="ball_{i}" type="sphere" size="{ball}" material="ball" mass="0.004" condim="6"
            friction="0.6 0.005 0.0005"/>
    </body>"""
        )
    walls = _ring("cup", CUP_WALLS, radius - wall, BOTTOM_THICKNESS, CUP_HEIGHT, wall, 0.0)
    return f"""
    <body name="cup" pos="{_vec(CUP_START)}">
      <freejoint name="cup"/>
      <geom name="cup_bottom" type="cylinder" size="{radius} {BOTTOM_THICKNESS / 2}"
            pos="0 0 {BOTTOM_THICKNESS / 2}" material="cup" mass="0.03"/>
      {walls}
    </body>{"".join(balls)}"""


def _bowl(styles: dict[str, ObjectStyle]) -> str:
    """The hollow bowl: a flat bottom and walls flaring out to a rim of diameter `size`.

    The walls do not touch the table (class ``clear_of_table``): the bottom carries the bowl.
    """
    rim, wall, tilt = styles["bowl"].size / 2, 0.004, 0.5  # tilt: rad from vertical
    inner = rim - wall - np.tan(tilt) * (BOWL_HEIGHT - BOTTOM_THICKNESS)
    walls = _ring("bowl", BOWL_WALLS, inner, BOTTOM_THICKNESS, BOWL_HEIGHT, wall, tilt)
    return f"""
    <body name="bowl" pos="0.5 0.2 0" childclass="clear_of_table">
      <freejoint name="bowl"/>
      <geom name="bowl_bottom" type="cylinder" size="{inner + wall:.5f} {BOTTOM_THICKNESS / 2}"
            pos="0 0 {BOTTOM_THICKNESS / 2}" material="bowl" mass="0.15" contype="3" conaffinity="3"/>
      {walls}
    </body>"""


def _pad(styles: dict[str, ObjectStyle]) -> str:
    """The cardboard target area: a thin square fixed on the table (placed by moving the body)."""
    half = styles["pad"].size / 2
    return f"""
    <body name="pad" pos="0.5 -0.2 0">
      <geom name="pad" type="box" size="{half} {half} 0.002" pos="0 0 0.002" material="pad"/>
    </body>"""


_OBJECT_BUILDERS = {"block": _block, "cup": _cup, "bowl": _bowl, "pad": _pad}
