"""A synthetic reach-and-grasp task, rendered with numpy: a data source for tests, smoke runs and demos.

A coloured square target lies at a random spot on a checkered table. The gripper starts at a random
pose above the table, moves to the target with a small yaw change, descends to z ~0.1 m and closes its
width from 0.08 m to 0.02 m. Two cameras watch:

- ``fixed``: a pinhole camera 0.9 m above the table, tilted ~20 degrees ("top-down-ish"), with depth
  (uint16 mm), intrinsics and camera-to-base extrinsics, so point-cloud policies can use it.
- ``in_hand``: a camera 8 cm above the TCP looking along the tool axis; it sees the two fingers (their
  gap is the gripper width) and the target once the gripper is close.

Images are ray-cast per pixel against the table plane, the target's top face and the gripper, so they
agree with the proprioception and actions geometrically.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from cage.data.episode import Episode
from cage.data.shards import write_shards

CAMERAS = ("fixed", "in_hand")
FPS = 10.0
WORKSPACE_XY = ((0.30, 0.75), (-0.30, 0.30))  # table area the TCP and target stay in, metres
TARGET_SIDE, TARGET_HEIGHT = 0.06, 0.03
OPEN_WIDTH, CLOSED_WIDTH = 0.08, 0.02
IN_HAND_OFFSET = 0.08  # in-hand camera behind the TCP along the tool axis
FINGER_HALF = np.array([0.012, 0.005])  # finger half extents along tool x and y
TARGET_COLOURS = np.array([[220, 40, 40], [40, 180, 60], [40, 80, 220], [230, 200, 30]], dtype=np.float64)


def synthetic_episodes(
    num_episodes: int,
    frames_per_episode: int = 40,
    image_size: int = 96,
    cameras: Sequence[str] = CAMERAS,
    seed: int = 0,
) -> Iterator[Episode]:
    """Generate synthetic reach-and-grasp episodes.

    Args:
        num_episodes: how many episodes.
        frames_per_episode: T, at least 2 (reaching, then closing the gripper).
        image_size: side of the square RGB (and depth) images.
        cameras: a subset of ("fixed", "in_hand").
        seed: episode i is generated from (seed, i) alone.

    Yields:
        Validated episodes (fixed camera depth, intrinsics and extrinsics included when it is rendered).
    """
    unknown = set(cameras) - set(CAMERAS)
    if unknown or not cameras:
        raise ValueError(f"cameras must be a non-empty subset of {CAMERAS}, got {tuple(cameras)}")
    if frames_per_episode < 2:
        raise ValueError(f"frames_per_episode must be >= 2, got {frames_per_episode}")
    for index in range(num_episodes):
        rng = np.random.default_rng([seed, index])
        yield _episode(rng, frames_per_episode, image_size, tuple(cameras), {"seed": seed, "episode": index})


def write_synthetic(
    out: str,
    episodes: int = 20,
    frames: int = 40,
    image_size: int = 96,
    seed: int = 0,
    overwrite: bool = False,
) -> str:
    """Write a synthetic shard set (both cameras, fixed-camera depth), as ``cage data synthetic`` does.

    Args:
        out: output folder.
        episodes: number of episodes.
        frames: frames per episode.
        image_size: image side in pixels.
        seed: generation seed.
        overwrite: replace an existing shard set in ``out``.

    Returns:
        Path of the manifest.
    """
    stream = synthetic_episodes(episodes, frames, image_size, CAMERAS, seed)
    return str(write_shards(stream, Path(out), fps=FPS, overwrite=overwrite))


def _episode(
    rng: np.random.Generator, num_frames: int, size: int, cameras: tuple[str, ...], meta: dict
) -> Episode:
    (x_lo, x_hi), (y_lo, y_hi) = WORKSPACE_XY
    start = np.array([rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi), rng.uniform(0.22, 0.30)])
    target = start[:2]
    while np.linalg.norm(target - start[:2]) < 0.12:  # the reach must be visible
        target = np.array([rng.uniform(x_lo + 0.05, x_hi - 0.05), rng.uniform(y_lo + 0.05, y_hi - 0.05)])
    goal = np.array([*target, rng.uniform(0.10, 0.12)])
    yaw0, yaw_change = rng.uniform(-0.4, 0.4), rng.uniform(-0.35, 0.35)
    colour = TARGET_COLOURS[rng.integers(len(TARGET_COLOURS))]

    # Planned trajectory: reach (smoothstep) over the first 70% of the frames, then close the gripper.
    num_reach = max(1, round(0.7 * num_frames))
    s = np.clip(np.arange(num_frames) / num_reach, 0.0, 1.0)
    s = s * s * (3 - 2 * s)
    xyz = start + s[:, None] * (goal - start)  # (T, 3)
    yaw = yaw0 + s * yaw_change
    closing = np.clip((np.arange(num_frames) - num_reach + 1) / max(1, num_frames - num_reach), 0.0, 1.0)
    width = OPEN_WIDTH + closing * (CLOSED_WIDTH - OPEN_WIDTH)
    rotations = np.stack([_tool_rotation(a) for a in yaw])  # (T, 3, 3)
    planned = np.concatenate([xyz, rotations[:, :2, :].reshape(-1, 6), width[:, None]], axis=1)

    # The command leads the measurement by one step; the measured TCP carries a little sensor noise.
    action = planned[np.minimum(np.arange(num_frames) + 1, num_frames - 1)].astype(np.float32)
    proprio = planned.copy()
    proprio[:, :3] += rng.normal(0.0, 5e-4, (num_frames, 3))
    proprio[:, 9] = np.clip(proprio[:, 9] + rng.normal(0.0, 5e-4, num_frames), 0.0, None)

    scene = _Scene(target=target, colour=colour)
    fixed_rotation, fixed_position = _fixed_camera_pose()
    fixed_k = _intrinsics(size, focal=1.2 * size)
    in_hand_k = _intrinsics(size, focal=0.8 * size)
    frames: dict[str, list[np.ndarray]] = {camera: [] for camera in cameras}
    depth = []
    for t in range(num_frames):
        tcp, rotation, w = proprio[t, :3], rotations[t], proprio[t, 9]
        if "fixed" in cameras:
            rgb, z = scene.render(fixed_k, size, fixed_rotation, fixed_position, gripper=(tcp, rotation, w))
            frames["fixed"].append(rgb)
            depth.append(np.round(z * 1000.0).astype(np.uint16))
        if "in_hand" in cameras:
            position = tcp - IN_HAND_OFFSET * rotation[:, 2]
            rgb, _ = scene.render(in_hand_k, size, rotation, position, fingers=w)
            frames["in_hand"].append(rgb)
    has_fixed = "fixed" in cameras
    return Episode(
        frames={camera: np.stack(images) for camera, images in frames.items()},
        proprio=proprio.astype(np.float32),
        action=action,
        timestamps=np.arange(num_frames, dtype=np.float64) / FPS,
        depth={"fixed": np.stack(depth)} if has_fixed else {},
        intrinsics={c: k for c, k in (("fixed", fixed_k), ("in_hand", in_hand_k)) if c in cameras},
        extrinsics={"fixed": _homogeneous(fixed_rotation, fixed_position)} if has_fixed else {},
        metadata={
            "task": "synthetic_reach_grasp",
            "source": "synthetic",
            "target_xy": target.tolist(),
            "target_colour": colour.astype(int).tolist(),
            **meta,
        },
    ).validate()


def _tool_rotation(yaw: float) -> np.ndarray:
    """Tool frame pointing down (z to -z of the base), turned by ``yaw`` about the vertical."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([-1.0, 1.0, -1.0])


def _fixed_camera_pose() -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-base rotation (columns: camera x, y, z in the base frame) and position."""
    position = np.array([0.20, 0.0, 0.90])
    forward = np.array([0.525, 0.0, 0.0]) - position  # look at the middle of the workspace
    z = forward / np.linalg.norm(forward)
    x = np.array([0.0, 1.0, 0.0])  # image right = base +y; image down = mostly base +x
    return np.stack([x, np.cross(z, x), z], axis=1), position


def _intrinsics(size: int, focal: float) -> np.ndarray:
    centre = (size - 1) / 2.0  # pixel centres at integer coordinates
    return np.array([[focal, 0.0, centre], [0.0, focal, centre], [0.0, 0.0, 1.0]])


def _homogeneous(rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    return pose


class _Scene:
    """Table plane (z = 0), the target's top face and the gripper, ray-cast per pixel."""

    def __init__(self, target: np.ndarray, colour: np.ndarray) -> None:
        self.target, self.colour = target, colour

    def render(
        self, k, size, rotation, position, gripper=None, fingers=None
    ) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (S, S, 3) and camera-frame depth (S, S) in metres.

        Args:
            k: (3, 3) intrinsics. size: image side S. rotation, position: camera-to-base pose.
            gripper: (tcp xyz, tool rotation, width) to draw as seen from outside (fixed camera).
            fingers: gripper width to draw as the in-hand camera sees its own fingers.
        """
        v, u = np.mgrid[0:size, 0:size].astype(np.float64)
        rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)  # (S, S, 3)
        directions = rays @ rotation.T  # base frame; the ray parameter is the camera-frame depth

        def hit(height: float) -> tuple[np.ndarray, np.ndarray]:
            # Rays are never horizontal here: both cameras look down.
            depth = (height - position[2]) / directions[..., 2]
            return depth, position[:2] + depth[..., None] * directions[..., :2]

        depth, table = hit(0.0)
        checker = (np.floor(table[..., 0] / 0.05) + np.floor(table[..., 1] / 0.05)) % 2
        rgb = np.array([150.0, 120.0, 90.0]) + 18.0 * (checker[..., None] - 0.5)
        rgb = np.broadcast_to(rgb, (size, size, 3)).copy()

        top_depth, top = hit(TARGET_HEIGHT)
        on_target = np.all(np.abs(top - self.target) < TARGET_SIDE / 2, axis=-1) & (top_depth > 0)
        rgb[on_target], depth = self.colour, np.where(on_target, top_depth, depth)

        if gripper is not None:
            tcp, tool, width = gripper
            g_depth, g_xy = hit(tcp[2])
            local = (g_xy - tcp[:2]) @ tool[:2, :2]  # into the tool's x / y axes (tool z is vertical)
            palm = np.linalg.norm(local, axis=-1) < 0.02
            drawn = palm | self._fingers(local, width)
            rgb[palm], rgb[drawn & ~palm] = (90.0, 90.0, 100.0), (20.0, 20.0, 20.0)
            depth = np.where(drawn, g_depth, depth)
        if fingers is not None:
            local = rays[..., :2] * IN_HAND_OFFSET  # the TCP plane, in camera (= tool) axes
            drawn = self._fingers(local, fingers)
            rgb[drawn], depth = (20.0, 20.0, 20.0), np.where(drawn, IN_HAND_OFFSET, depth)
        return np.clip(rgb, 0, 255).astype(np.uint8), depth

    @staticmethod
    def _fingers(local: np.ndarray, width: float) -> np.ndarray:
        """Mask of the two fingers, at tool y = +-(width / 2 + finger half thickness)."""
        offset = np.array([0.0, width / 2 + FINGER_HALF[1]])
        return np.all(np.abs(local - offset) < FINGER_HALF, -1) | np.all(
            np.abs(local + offset) < FINGER_HALF, -1
        )
