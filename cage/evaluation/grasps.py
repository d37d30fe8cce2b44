"""How each trial's grasp went: where the gripper first closed, relative to the object it was to grasp.

A stage rate says how many grasps failed, not how. Per trial this finds the first control step whose width
command falls below `CLOSED_WIDTH` and takes the TCP's offset from the object's starting position there,
in the object's frame (x along its yaw), and the TCP's height; for a trial that never closed, the step at
which the TCP first came down (within `DOWN_MARGIN` of its lowest). Missed grasps then tell apart a gripper
that closed beside the object, one that closed too high, and one that came down and never closed
(docs/learning-on-cpu.md).

The object is the first of a trial's starting positions (`cage.sim`'s tasks list the grasped object first:
Transport's block, Dumping's cup).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from cage.evaluation.records import Trajectory

CLOSED_WIDTH = 0.01  # m: a width command below this closes on a 4.5 cm block; the experts command 0
DOWN_MARGIN = 0.01  # m above its lowest: a TCP this low has come down
GRASP_STAGE = "grasp"
OUTCOMES = ("grasped", "missed", "never_closed")  # missed: closed, and did not grasp


def grasp_attempt(record: Mapping[str, Any], trajectory: Trajectory) -> dict[str, Any] | None:
    """One trial's attempt: ``{"closed_at": step or None, "offset": [x, y] (m), "height": z (m)}``.

    None when the record holds no starting position (an operator-scored trial).
    """
    objects = (record.get("position") or {}).get("objects") or {}
    if not objects or len(trajectory.commands) == 0:
        return None
    start = next(iter(objects.values()))
    xy, yaw = np.asarray(start["xy"], dtype=np.float64), float(start.get("yaw", 0.0))
    poses = np.asarray(trajectory.poses[: len(trajectory.commands)], dtype=np.float64)
    closing = np.flatnonzero(np.asarray(trajectory.commands)[:, 9] < CLOSED_WIDTH)
    down = np.flatnonzero(poses[:, 2] <= poses[:, 2].min() + DOWN_MARGIN)  # where it first came down
    step = int(closing[0] if len(closing) else down[0])
    x, y = poses[step, :2] - xy
    cos, sin = np.cos(yaw), np.sin(yaw)
    offset = [cos * x + sin * y, -sin * x + cos * y]  # in the object's frame
    return {
        "closed_at": step if len(closing) else None,
        "offset": [round(float(v), 4) for v in offset],
        "height": round(float(poses[step, 2]), 4),
    }


def attempt_outcome(record: Mapping[str, Any]) -> str:
    """One of `OUTCOMES` for a record with a ``grasp_attempt``."""
    if record["stages"].get(GRASP_STAGE):
        return "grasped"
    return "missed" if record["grasp_attempt"]["closed_at"] is not None else "never_closed"


def summarize_attempts(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per outcome (grasped, missed: closed and did not grasp, never closed): the count, and the median
    horizontal distance from the object and height of the TCP (m) at the first close (never closed: where
    it came down)."""
    groups: dict[str, list[Mapping[str, Any]]] = {outcome: [] for outcome in OUTCOMES}
    for record in records:
        if record.get("grasp_attempt") is not None:
            groups[attempt_outcome(record)].append(record["grasp_attempt"])
    summary = {}
    for name, attempts in groups.items():
        distances = [float(np.hypot(*a["offset"])) for a in attempts]
        heights = [a["height"] for a in attempts]
        summary[name] = {
            "trials": len(attempts),
            "median_distance": round(float(np.median(distances)), 4) if attempts else None,
            "median_height": round(float(np.median(heights)), 4) if attempts else None,
        }
    return summary


def add_grasp_attempts(results: dict[str, Any], trajectories: Mapping[str, Sequence[Trajectory]]) -> bool:
    """Adds ``grasp_attempt`` to every record of ``results`` and ``grasp_attempts`` to every level.

    Returns whether it did: only for a task with a grasp stage, and levels with trajectories.
    """
    if GRASP_STAGE not in results["stages"]:
        return False
    added = False
    for level, entry in results["levels"].items():
        if level not in trajectories:
            continue
        for record, trajectory in zip(entry["records"], trajectories[level], strict=True):
            record["grasp_attempt"] = grasp_attempt(record, trajectory)
        entry["grasp_attempts"] = summarize_attempts(entry["records"])
        added = True
    return added
