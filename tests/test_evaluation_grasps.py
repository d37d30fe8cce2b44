"""Grasp attempts: where the gripper first closed relative to the object, in the object's frame."""

from __future__ import annotations

import numpy as np
import pytest

from cage.evaluation.grasps import add_grasp_attempts, grasp_attempt, summarize_attempts
from cage.evaluation.plots import plot_grasp_attempts
from cage.evaluation.records import Trajectory

OPEN, CLOSED = 0.08, 0.0


def trajectory(path: list[tuple[float, float, float, float]]) -> Trajectory:
    """(x, y, z, width command) per step -> poses (the pose before each command) and commands."""
    rows = np.zeros((len(path), 10), np.float32)
    rows[:, :3], rows[:, 9] = [p[:3] for p in path], [p[3] for p in path]
    rows[:, 3:9] = [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0]  # top-down
    return Trajectory(poses=np.concatenate([rows, rows[-1:]]), commands=rows)


def record(grasped: bool, yaw: float = 0.0) -> dict:
    position = {"objects": {"block": {"xy": [0.5, 0.1], "yaw": yaw}}}
    return {"stages": {"reach": True, "grasp": grasped, "drop": False}, "position": position}


def test_the_first_close_is_measured_in_the_objects_frame() -> None:
    path = [(0.5, 0.3, 0.2, OPEN), (0.52, 0.12, 0.1, OPEN), (0.52, 0.1, 0.03, CLOSED), (0.5, 0.1, 0, CLOSED)]
    attempt = grasp_attempt(record(False, yaw=np.pi / 2), trajectory(path))
    # 2 cm along the base's x is 2 cm against the object's y when the object is turned by 90 degrees.
    assert attempt["closed_at"] == 2 and attempt["height"] == pytest.approx(0.03)
    np.testing.assert_allclose(attempt["offset"], [0.0, -0.02], atol=1e-4)


def test_a_gripper_that_never_closed_is_placed_where_it_came_down() -> None:
    path = [(0.5, 0.1, 0.2, OPEN), (0.53, 0.1, 0.1, OPEN), (0.54, 0.1, 0.012, OPEN), (0.56, 0.1, 0.008, OPEN)]
    attempt = grasp_attempt(record(False), trajectory(path))
    assert attempt["closed_at"] is None and attempt["height"] == pytest.approx(0.012)  # within 1 cm of 0.008
    np.testing.assert_allclose(attempt["offset"], [0.04, 0.0], atol=1e-4)
    assert grasp_attempt({"stages": {"grasp": False}}, trajectory(path)) is None  # no starting position


def test_levels_get_attempts_by_outcome_and_a_figure() -> None:
    closes_on_it = trajectory([(0.5, 0.1, 0.1, OPEN), (0.501, 0.1, 0.02, CLOSED)])
    closes_beside = trajectory([(0.5, 0.1, 0.1, OPEN), (0.55, 0.1, 0.02, CLOSED)])
    stands = trajectory([(0.5, 0.1, 0.1, OPEN), (0.53, 0.1, 0.01, OPEN)])
    records = [record(True), record(False), record(False)]
    results = {
        "task": "transport", "stages": ["reach", "grasp", "drop"], "policy": {"name": "CAGE"},
        "levels": {"L0": {"records": records}, "L2": {"records": [record(False)]}},
    }  # fmt: skip
    assert add_grasp_attempts(results, {"L0": [closes_on_it, closes_beside, stands]})
    summary = results["levels"]["L0"]["grasp_attempts"]
    assert [s["trials"] for s in summary.values()] == [1, 1, 1]  # grasped, missed, never closed
    assert summary["grasped"]["median_distance"] == pytest.approx(0.001, abs=1e-4)
    assert summary["missed"]["median_distance"] == pytest.approx(0.05, abs=1e-4)
    assert summary["never_closed"]["median_height"] == pytest.approx(0.01)
    assert "grasp_attempts" not in results["levels"]["L2"]  # no trajectories: nothing to measure
    assert summarize_attempts([])["grasped"] == {"trials": 0, "median_distance": None, "median_height": None}
    assert plot_grasp_attempts(results).startswith(b"\x89PNG\r\n\x1a\n")
    no_grasp = {**results, "stages": ["pour"]}
    assert not add_grasp_attempts(no_grasp, {"L0": [closes_on_it] * 3})
