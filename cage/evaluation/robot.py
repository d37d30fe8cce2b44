"""Real-robot evaluation, scored by the operator: ``cage evaluate robot positions | score``.

The paper's protocol: test positions are drawn beforehand for each task and the workspace is set up by
them, so that every method meets the same trials; after each trial the operator records the stages the
robot reached (and, for Dumping and Chopping, the balls poured or the chops made). The report is the
simulator's (``results.json``, CSV, bar chart, positions; `cage.evaluation.report`), so real and
simulated results read, compare and log to MLflow the same way.

- `robot_positions`: the positions, as ``positions.json``, a table (``positions.csv``) and a top-down map
  (``positions.png``) to place the objects by.
- `score_trials`: the prompts. Stages are entered as the number reached in order (a later stage cannot
  count after an earlier one failed); counts are checked against their range. Every answer is saved at
  once (``scores.json``), so an interrupted session resumes at the next trial with nothing lost; the file
  records the policy and the positions file its trials belong to, and a session of another one is
  refused rather than mixed in.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, TextIO

from cage.evaluation.artifacts import write_report
from cage.evaluation.positions import check_positions, load_positions, positions_document, to_json
from cage.evaluation.records import TrialRecord
from cage.evaluation.report import build_results
from cage.evaluation.rollout import RolloutConfig
from cage.utils import refuse_to_replace, write_atomic

SCORES_NAME = "scores.json"
# 1: scores.json records the policy and the positions file of its trials. Files without the field predate
# that and cannot be checked: they are refused, not resumed.
SCORES_FORMAT = 1
# The entries of the report's ``policy`` that tell one policy from another (`cage evaluate robot score`
# gives the folder, or the URI of a downloaded one, and the MLflow run that trained it).
POLICY_IDENTITY = ("name", "folder", "run_id")


@dataclass(frozen=True)
class RobotTask:
    """A task as an operator scores it: stages in order and counted extras (name -> (min, max))."""

    name: str
    stages: tuple[str, ...]
    counts: dict[str, tuple[int, int]] = field(default_factory=dict)
    max_steps: int = 0  # not used on a robot; the report's schema has it


# The paper's three tasks (its Fig. "Tasks"): Dumping counts the balls poured (# ball), Chopping the chops.
ROBOT_TASKS = {
    "transport": RobotTask("transport", ("reach", "grasp", "drop")),
    "dumping": RobotTask("dumping", ("grasp", "pour", "place"), {"balls_in_bowl": (0, 10)}),
    "chopping": RobotTask("chopping", ("grasp", "chop", "place"), {"chops": (0, 50)}),
}


def robot_positions(
    task: str,
    trials: int = 15,
    seed: int = 500,
    out: str = "outputs/robot/positions",
    overwrite: bool = False,
) -> dict[str, Any]:
    """Draw the evaluation positions of a task beforehand and write them to place the objects by.

    Args:
        task: a task with a layout (its object regions in the robot base frame): ``transport`` or
            ``dumping`` (cage.sim's task specs, which mirror the paper's real workspace).
        trials: number of trials (the paper: 15).
        seed: seed of the draw (the official code's: 500).
        out: folder for ``positions.json``, ``positions.csv`` and ``positions.png``.
        overwrite: replace the positions already in ``out`` (a workspace may have been set up by them).

    Returns:
        The positions document.
    """
    from cage.evaluation.plots import plot_positions
    from cage.sim import task_spec

    if trials < 1:
        raise ValueError(f"need trials >= 1, got {trials=}")
    folder = Path(out)
    refuse_to_replace(folder / "positions.json", overwrite, "evaluation positions")
    document = positions_document(task_spec(task), trials, seed)
    folder.mkdir(parents=True, exist_ok=True)
    write_atomic(folder / "positions.json", to_json(document).encode())
    write_atomic(folder / "positions.csv", positions_table(document).encode())
    write_atomic(folder / "positions.png", plot_positions(document))
    return document


def positions_table(document: Mapping[str, Any]) -> str:
    """One row per trial and object: x and y in metres (robot base frame), yaw in degrees."""
    lines = ["trial,object,x_m,y_m,yaw_deg"]
    for trial, position in enumerate(document["positions"]):
        for name, pose in position["objects"].items():
            x, y = pose["xy"]
            lines.append(f"{trial},{name},{x:.3f},{y:.3f},{math.degrees(pose['yaw']):.1f}")
    return "\n".join(lines) + "\n"


def score_trials(
    policy: Any,
    task: str,
    level: str,
    out: str,
    trials: int = 15,
    positions: str | None = None,
    policy_info: Mapping[str, Any] | None = None,
    stdin: TextIO | None = None,
    stdout: TextIO | None = None,
) -> dict[str, Any]:
    """Prompt the operator for every trial of one level and write the report.

    Args:
        policy: the evaluated policy, or its stand-in with ``cameras``, ``obs_horizon`` and
            ``action_horizon`` (what the report's ``policy`` holds; `cage evaluate robot score` builds it
            from the policy folder without loading weights).
        task: ``transport``, ``dumping`` or ``chopping``.
        level: the level's name (L0, L1_bg, L1_obj, L1_cam, L2 ...), recorded as the report's level.
        out: the report folder; ``scores.json`` there holds the answers so far, and a session started
            again on the same folder resumes after them (the same task, level, trials, policy and
            positions file only).
        trials: number of trials.
        positions: the positions file the workspace was set up by (`robot_positions`), shown at each
            prompt and kept in the report.
        policy_info: extra entries for the report's ``policy`` (its name, folder and run id; see
            POLICY_IDENTITY).
        stdin: where answers come from (default: the terminal). stdout: where prompts go.

    Returns:
        The ``results.json`` document, once every trial is scored.

    Raises:
        ValueError: ``out`` holds the scores of another session (task, level, trials, policy or positions
            file), before any prompt.
    """
    stdin, stdout = stdin or sys.stdin, stdout or sys.stdout
    spec = ROBOT_TASKS.get(task)
    if spec is None:
        raise ValueError(f"unknown task {task!r}; scored tasks: {list(ROBOT_TASKS)}")
    layouts = None
    if positions is not None:
        layouts = load_positions(positions)
        # Checked against its own objects: a task without a simulator layout (Chopping) has its own file.
        layout = SimpleNamespace(name=task, objects=tuple(layouts.get("regions") or ()))
        check_positions(layouts, layout, trials, where=str(positions))
    session = {
        "format_version": SCORES_FORMAT,
        "task": task,
        "level": level,
        "trials": trials,
        "policy": _policy_identity(policy, policy_info),
        # The path and the content: positions drawn again into the same file are other trials.
        "positions_file": None if positions is None else str(Path(positions).resolve()),
        "positions_sha256": None if positions is None else _sha256(Path(positions)),
    }
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    saved = _load_scores(folder / SCORES_NAME, session)
    if saved["trials_scored"]:
        print(f"resuming: {len(saved['trials_scored'])} of {trials} trials already scored", file=stdout)
    while len(saved["trials_scored"]) < trials:
        trial = len(saved["trials_scored"])
        where = _describe_position(layouts["positions"][trial]) if layouts else ""
        print(f"\n{task} {level}, trial {trial + 1} of {trials}{where}", file=stdout)
        question = f"stages reached, in order ({', '.join(spec.stages)})"
        try:
            reached = _ask_int(stdin, stdout, question, 0, len(spec.stages))
            counts = {
                name: _ask_int(stdin, stdout, name, low, high) for name, (low, high) in spec.counts.items()
            }
        except KeyboardInterrupt:
            raise InterruptedError(
                f"interrupted at trial {trial + 1}; the {trial} trials scored are kept in "
                f"{folder / SCORES_NAME}: the same command resumes"
            ) from None
        saved["trials_scored"].append({"reached": reached, "counts": counts})
        write_atomic(folder / SCORES_NAME, json.dumps(saved, indent=2).encode())  # each answer kept at once
    records = [
        TrialRecord(
            trial=i,
            seed=0,
            position=layouts["positions"][i] if layouts else None,
            stages={s: k < answer["reached"] for k, s in enumerate(spec.stages)},
            task_info=dict(answer["counts"]),
            success=answer["reached"] == len(spec.stages),
        )  # fmt: skip
        for i, answer in enumerate(saved["trials_scored"])
    ]
    results = build_results(
        spec, {level: records}, RolloutConfig(max_steps=1), policy, seed=0, wall_s=0.0,
        settings={"scored_by": "operator", "positions_file": positions}, policy_info=policy_info,
    )  # fmt: skip
    results["settings"].pop("rollout")  # no simulated rollout ran
    write_report(folder, results, layouts, {})
    return results


def _describe_position(position: Mapping[str, Any]) -> str:
    objects = [
        f"{name} at ({pose['xy'][0]:.3f}, {pose['xy'][1]:.3f}) m, yaw {math.degrees(pose['yaw']):.0f} deg"
        for name, pose in position["objects"].items()
    ]
    return ": " + "; ".join(objects)


def _ask_int(stdin: TextIO, stdout: TextIO, what: str, low: int, high: int) -> int:
    """Ask until the answer is a whole number in [low, high]; end of input is an error, not a hang."""
    while True:
        print(f"  {what} [{low}-{high}]: ", end="", file=stdout, flush=True)
        line = stdin.readline()
        if not line:
            raise EOFError(f"input ended before '{what}' was answered; the answers so far are kept")
        text = line.strip()
        if text.isdigit() and low <= int(text) <= high:
            return int(text)
        print(f"  '{text}' is not a whole number from {low} to {high}", file=stdout)


def _policy_identity(policy: Any, policy_info: Mapping[str, Any] | None) -> dict[str, Any]:
    """The POLICY_IDENTITY entries of the report's ``policy`` (`build_results` names it the same way)."""
    entry = {"name": type(policy).__name__, **(policy_info or {})}
    return {key: entry[key] for key in POLICY_IDENTITY if key in entry}


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _load_scores(path: Path, session: Mapping[str, Any]) -> dict[str, Any]:
    """The answers ``path`` holds, checked to be of this ``session``; none when there is no file."""
    if not path.is_file():
        return {**session, "trials_scored": []}
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc}); move it away to start the level again") from exc
    if not isinstance(saved, dict) or not isinstance(saved.get("trials_scored"), list):
        raise ValueError(
            f"{path}: not a scores file (no 'trials_scored'); move it away to start the level again"
        )
    again = f"score into another --out, or move {path} away to score the level again"
    version = saved.get("format_version")
    if version != SCORES_FORMAT:
        why = (
            "is missing: the file predates the record of the policy and positions file its trials were "
            "scored with, so resuming could mix two policies' trials"
            if version is None
            else f"is {version!r}, this cage reads {SCORES_FORMAT}"
        )
        raise ValueError(f"{path}: field 'format_version' {why}; {again}")
    task, level, trials = session["task"], session["level"], session["trials"]
    if (saved.get("task"), saved.get("level"), saved.get("trials")) != (task, level, trials):
        raise ValueError(
            f"{path} holds scores of {saved.get('task')} {saved.get('level')} with {saved.get('trials')} "
            f"trials, not {task} {level} with {trials}: use another --out for this level"
        )
    identity = [(f"policy.{key}", "another policy") for key in POLICY_IDENTITY] + [
        ("positions_file", "another positions file"),
        ("positions_sha256", "other positions (the file was written again since)"),
    ]
    for name, other in identity:
        old, new = _field(saved, name), _field(session, name)
        if old != new:
            raise ValueError(
                f"{path}: field {name!r} is {old!r}, this session's is {new!r}: its "
                f"{len(saved['trials_scored'])} trials were scored with {other}; {again}"
            )
    return saved


def _field(document: Mapping[str, Any], name: str) -> Any:
    """``document``'s value at a dotted ``name`` (``policy.folder``); None where it has none."""
    for key in name.split("."):
        document = document.get(key) if isinstance(document, Mapping) else None
    return document
