"""The compiled scene at run time: named handles, object placement, gripper state, contacts, stepping."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import mujoco
import numpy as np

from cage.sim import scene, textures
from cage.sim.geometry import matrix_to_quat, quat_to_matrix, slerp
from cage.sim.levels import Level

CONTROL_HZ = 10.0
SUBSTEPS = round(1.0 / CONTROL_HZ / scene.TIMESTEP)  # physics steps per control tick
TARGET_UPDATES = 10  # the mocap target moves towards a new command in this many increments per tick


class Physics:
    """MuJoCo model and data of one scene, with the handles tasks, experts and the env need.

    Args:
        objects: object bodies of the task (see `scene.build_mjcf`).
        level: appearance of the scene.
        image_size: side of the rendered images.
    """

    def __init__(self, objects: Sequence[str], level: Level, image_size: int) -> None:
        self.model = mujoco.MjModel.from_xml_string(scene.build_mjcf(objects, level, image_size))
        self.data = mujoco.MjData(self.model)
        self._paint_table(level.background.texture)
        self._tcp = self._id(mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self._mocap = self.model.body_mocapid[self._id(mujoco.mjtObj.mjOBJ_BODY, "target")]
        self._finger_qpos = [
            self.model.jnt_qposadr[self._id(mujoco.mjtObj.mjOBJ_JOINT, f"finger_{side}")]
            for side in ("left", "right")
        ]
        self.finger_geoms = {
            side: frozenset([self._id(mujoco.mjtObj.mjOBJ_GEOM, f"finger_{side}")])
            for side in ("left", "right")
        }
        self.gripper_geoms = frozenset(
            g
            for g in range(self.model.ngeom)
            if self.model.body_rootid[self.model.geom_bodyid[g]] == self.body("gripper")
        )
        self.table_geom = self._id(mujoco.mjtObj.mjOBJ_GEOM, "table")
        self._initial_qpos = self.data.qpos.copy()
        self._body_geoms: dict[str, frozenset[int]] = {}
        self._target = (np.array(scene.HOME_POSITION), matrix_to_quat(scene.HOME_ROTATION))

    # ------------------------------------------------------------------------------------------- handles

    def _id(self, kind: mujoco.mjtObj, name: str) -> int:
        index = mujoco.mj_name2id(self.model, kind, name)
        if index < 0:
            raise KeyError(f"scene has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
        return index

    def body(self, name: str) -> int:
        """Body id of ``name``."""
        return self._id(mujoco.mjtObj.mjOBJ_BODY, name)

    def camera(self, name: str) -> int:
        """Camera id of ``name``."""
        return self._id(mujoco.mjtObj.mjOBJ_CAMERA, name)

    def body_geoms(self, name: str) -> frozenset[int]:
        """Geom ids of body ``name``."""
        if name not in self._body_geoms:
            body = self.body(name)
            self._body_geoms[name] = frozenset(np.flatnonzero(self.model.geom_bodyid == body).tolist())
        return self._body_geoms[name]

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and rotation (3, 3) of body ``name`` in the base frame."""
        body = self.body(name)
        return self.data.xpos[body].copy(), self.data.xmat[body].reshape(3, 3).copy()

    def body_velocity(self, name: str) -> np.ndarray:
        """Linear velocity (3,) of body ``name``'s frame in the base frame."""
        velocity = np.empty(6)
        mujoco.mj_objectVelocity(
            self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, self.body(name), velocity, 0
        )
        return velocity[3:]

    # ------------------------------------------------------------------------------------------- gripper

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured TCP position (3,) and rotation (3, 3)."""
        return self.data.site_xpos[self._tcp].copy(), self.data.site_xmat[self._tcp].reshape(3, 3).copy()

    def target_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The commanded TCP pose the mocap target holds: position (3,) and rotation (3, 3)."""
        return self._target[0].copy(), quat_to_matrix(self._target[1])

    def finger_positions(self) -> tuple[float, float]:
        """Each finger's travel from the closed position (m): left, right; both in [0, MAX_WIDTH / 2]."""
        left, right = self._finger_qpos
        return float(self.data.qpos[left]), float(self.data.qpos[right])

    def width(self) -> float:
        """Measured opening between the finger pads (m)."""
        return sum(self.finger_positions())

    def touching(self, geoms_a: Iterable[int], geoms_b: Iterable[int]) -> bool:
        """Whether any geom of ``geoms_a`` is in contact with any geom of ``geoms_b``."""
        a, b = frozenset(geoms_a), frozenset(geoms_b)
        contacts = self.data.contact
        for g1, g2 in zip(contacts.geom1[: self.data.ncon], contacts.geom2[: self.data.ncon], strict=True):
            if (g1 in a and g2 in b) or (g1 in b and g2 in a):
                return True
        return False

    def held(self, geoms: Iterable[int]) -> bool:
        """Whether both fingers touch ``geoms``."""
        geoms = frozenset(geoms)
        return all(self.touching(fingers, geoms) for fingers in self.finger_geoms.values())

    # ------------------------------------------------------------------------------------------- placement

    def reset(self) -> None:
        """Everything back to the built state, the gripper open at its home pose."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self._initial_qpos
        for adr in self._finger_qpos:
            self.data.qpos[adr] = scene.MAX_WIDTH / 2
        self.data.ctrl[:] = scene.MAX_WIDTH / 2
        self._target = (np.array(scene.HOME_POSITION), matrix_to_quat(scene.HOME_ROTATION))
        self.data.mocap_pos[self._mocap], self.data.mocap_quat[self._mocap] = self._target
        mujoco.mj_forward(self.model, self.data)

    def place(self, name: str, xy: Sequence[float], yaw: float, carry: Sequence[str] = ()) -> None:
        """Put object ``name`` at ``xy`` on the table, turned by ``yaw`` (rad) about z.

        Bodies in ``carry`` (e.g. the balls in the cup) keep their pose relative to the object. A body
        without a joint (the pad) is moved in the model itself.
        """
        body = self.body(name)
        turn = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        if self.model.body_jntnum[body] == 0:
            self.model.body_pos[body, :2] = xy
            self.model.body_quat[body] = turn
        else:
            adr = self.model.jnt_qposadr[self.model.body_jntadr[body]]
            origin = self._initial_qpos[adr : adr + 3]
            position = np.array([xy[0], xy[1], origin[2]])
            self.data.qpos[adr : adr + 3], self.data.qpos[adr + 3 : adr + 7] = position, turn
            rotation = quat_to_matrix(turn)
            for other in carry:
                o_adr = self.model.jnt_qposadr[self.model.body_jntadr[self.body(other)]]
                relative = self._initial_qpos[o_adr : o_adr + 3] - origin
                self.data.qpos[o_adr : o_adr + 3] = position + rotation @ relative
        mujoco.mj_forward(self.model, self.data)

    def settle(self, seconds: float) -> None:
        """Let the objects come to rest with the gripper holding its target."""
        mujoco.mj_step(self.model, self.data, nstep=max(1, round(seconds / scene.TIMESTEP)))

    # ------------------------------------------------------------------------------------------- control

    def step(self, position: np.ndarray, rotation: np.ndarray, width: float) -> None:
        """One control tick: move the target to the commanded TCP pose (in even increments) and the fingers.

        Args:
            position: (3,) commanded TCP position.
            rotation: (3, 3) commanded TCP rotation.
            width: commanded finger opening (m), clipped to [0, MAX_WIDTH].
        """
        start_position, start_quat = self._target
        quat = matrix_to_quat(rotation)
        self.data.ctrl[:] = np.clip(width, 0.0, scene.MAX_WIDTH) / 2
        for k in range(1, TARGET_UPDATES + 1):
            s = k / TARGET_UPDATES
            self.data.mocap_pos[self._mocap] = start_position + s * (position - start_position)
            self.data.mocap_quat[self._mocap] = slerp(start_quat, quat, s)
            mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS // TARGET_UPDATES)
        self._target = (np.asarray(position, dtype=np.float64).copy(), quat)

    # ------------------------------------------------------------------------------------------- looks

    def _paint_table(self, texture: str) -> None:
        tex = self._id(mujoco.mjtObj.mjOBJ_TEXTURE, "table")
        pixels = textures.make_texture(texture)
        channels = self.model.tex_nchannel[tex]
        if channels == 4:
            pixels = np.concatenate([pixels, np.full((*pixels.shape[:2], 1), 255, np.uint8)], axis=-1)
        start = self.model.tex_adr[tex]
        self.model.tex_data[start : start + pixels.size] = pixels.reshape(-1)
