"""Pose helpers in numpy for the simulator (the torch versions for training live in `cage.data.actions`).

Conventions are those of `cage.data.actions`: a pose is 10-D, xyz (m) + rot6d + gripper width (m), in the
robot base frame, and rot6d holds the first two *rows* of the rotation matrix, decoded by Gram-Schmidt.
Quaternions are MuJoCo's (w, x, y, z).
"""

from __future__ import annotations

import mujoco
import numpy as np


def matrix_to_rot6d(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) -> (6,): the first two rows."""
    return np.asarray(rotation, dtype=np.float64)[:2, :].reshape(6)


def rot6d_to_matrix(rot6d: np.ndarray) -> np.ndarray:
    """(6,) -> (3, 3) by Gram-Schmidt on the two rows; raises ValueError on a degenerate input."""
    a1, a2 = np.asarray(rot6d[:3], dtype=np.float64), np.asarray(rot6d[3:6], dtype=np.float64)
    n1 = np.linalg.norm(a1)
    if n1 < 1e-6:
        raise ValueError(f"rot6d {np.round(rot6d, 4).tolist()}: first row has zero length")
    b1 = a1 / n1
    a2 = a2 - (b1 @ a2) * b1
    n2 = np.linalg.norm(a2)
    if n2 < 1e-6:
        raise ValueError(f"rot6d {np.round(rot6d, 4).tolist()}: the two rows are parallel")
    b2 = a2 / n2
    return np.stack([b1, b2, np.cross(b1, b2)])


def pose10(position: np.ndarray, rotation: np.ndarray, width: float) -> np.ndarray:
    """xyz (3,), rotation (3, 3), width -> float64 (10,)."""
    return np.concatenate([position, matrix_to_rot6d(rotation), [width]])


def matrix_to_quat(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) -> unit quaternion (4,) (w, x, y, z)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).reshape(9))
    return quat


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Quaternion (4,) (w, x, y, z) -> (3, 3)."""
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat, dtype=np.float64))
    return matrix.reshape(3, 3)


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (4,), s in [0, 1], along the shorter arc."""
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly equal: linear interpolation is exact enough and avoids 0 / 0
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)


def rotation_angle(r0: np.ndarray, r1: np.ndarray) -> float:
    """Angle (rad) of the relative rotation between two (3, 3) rotations."""
    cos = (np.trace(r0.T @ r1) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation (3, 3) by ``angle`` (rad) about the unit ``axis`` (3,)."""
    quat = np.empty(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=np.float64), float(angle))
    return quat_to_matrix(quat)


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation (3, 3) of a camera at ``position`` looking at ``target``, OpenCV axes as columns.

    Columns: camera x (image right), y (image down), z (viewing direction), in the parent frame.
    """
    forward = np.asarray(target, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-6:
        raise ValueError(f"look_at: viewing direction {forward.round(3).tolist()} is parallel to up {up}")
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(forward, right), forward], axis=1)


def mujoco_xyaxes(opencv_rotation: np.ndarray) -> str:
    """MJCF ``xyaxes`` of a camera whose OpenCV axes are the columns of ``opencv_rotation`` (3, 3).

    A MuJoCo camera looks along its -z with y up: x_mj = x_cv, y_mj = -y_cv.
    """
    x, y = opencv_rotation[:, 0], -opencv_rotation[:, 1]
    return " ".join(f"{v:.6f}" for v in (*x, *y))


def homogeneous(rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) position -> (4, 4) transform."""
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    return pose


def pinhole_intrinsics(size: int, fovy_deg: float) -> np.ndarray:
    """(3, 3) intrinsics of a square image of side ``size`` with vertical field of view ``fovy_deg``.

    Pixel centres at integer coordinates, so the principal point is at (size - 1) / 2.
    """
    focal = (size / 2.0) / np.tan(np.deg2rad(fovy_deg) / 2.0)
    centre = (size - 1) / 2.0
    return np.array([[focal, 0.0, centre], [0.0, focal, centre], [0.0, 0.0, 1.0]])
