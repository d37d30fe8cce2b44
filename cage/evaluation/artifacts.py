"""The files of an evaluation report, each written atomically (temporary name, then rename)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cage.evaluation import plots
from cage.evaluation.grasps import add_grasp_attempts
from cage.evaluation.media import compose, encode_video
from cage.evaluation.positions import to_json
from cage.evaluation.records import Trajectory, TrialRecord, VideoFrame
from cage.utils import safe_file_name, write_atomic

CONTROL_HZ = 10  # the simulator's control rate (one env.step = 0.1 s)
TRAJECTORIES, TRAJECTORIES_PLOT = "trajectories.npz", "trajectories.png"
EXPERT_TRAJECTORIES = "expert_trajectories.npz"
GRASPS_PLOT = "grasp_attempts.png"


def write_report(
    out: Path,
    results: dict[str, Any],
    positions: Mapping[str, Any] | None,
    videos: Mapping[str, tuple[bytes, str]],
    trajectories: Mapping[str, Sequence[Trajectory]] | None = None,
    references: Mapping[str, Sequence[Trajectory]] | None = None,
) -> None:
    """Write every artifact atomically, ``results.json`` last (its presence means a complete report).

    ``trajectories`` (level -> one per trial, in trial order) become ``trajectories.npz``
    (`trajectories_npz`) and ``trajectories.png`` (`plots.plot_trajectories`), ``references`` (the same
    for the expert from each trial's position) ``expert_trajectories.npz`` and the plot's reference
    lines; without them a replaced report's files are removed.
    """
    out.mkdir(parents=True, exist_ok=True)
    written = {f"videos/{safe_file_name(level)}{suffix}" for level, (_, suffix) in videos.items()}
    for stale in sorted((out / "videos").glob("*")) if (out / "videos").is_dir() else []:
        if stale.is_file() and f"videos/{stale.name}" not in written:  # a replaced report's other levels
            stale.unlink()
    for level, (data, suffix) in videos.items():
        relative = f"videos/{safe_file_name(level)}{suffix}"
        (out / "videos").mkdir(exist_ok=True)
        write_atomic(out / relative, data)
        results["artifacts"]["videos"][level] = relative
    if positions is not None:
        write_atomic(out / "positions.json", to_json(positions).encode())
        write_atomic(out / "positions.png", plots.plot_positions(positions))
    else:  # an operator-scored evaluation without a positions file
        for key in ("positions", "positions_plot"):
            results["artifacts"].pop(key)
    references = references if trajectories else None
    if references:
        write_atomic(out / EXPERT_TRAJECTORIES, trajectories_npz(references))
        results["artifacts"]["expert_trajectories"] = EXPERT_TRAJECTORIES
    else:
        (out / EXPERT_TRAJECTORIES).unlink(missing_ok=True)
    if trajectories:
        write_atomic(out / TRAJECTORIES, trajectories_npz(trajectories))
        write_atomic(out / TRAJECTORIES_PLOT, plots.plot_trajectories(results, trajectories, references))
        results["artifacts"] |= {"trajectories": TRAJECTORIES, "trajectories_plot": TRAJECTORIES_PLOT}
    else:
        (out / TRAJECTORIES).unlink(missing_ok=True)
        (out / TRAJECTORIES_PLOT).unlink(missing_ok=True)
    if trajectories and add_grasp_attempts(results, trajectories):
        write_atomic(out / GRASPS_PLOT, plots.plot_grasp_attempts(results))
        results["artifacts"]["grasp_attempts_plot"] = GRASPS_PLOT
    else:
        (out / GRASPS_PLOT).unlink(missing_ok=True)
    write_atomic(out / "results.csv", results_csv(results).encode())
    write_atomic(out / "results.png", plots.plot_results(results))
    write_atomic(out / "results.json", (json.dumps(results, indent=2) + "\n").encode())


def trajectories_npz(trajectories: Mapping[str, Sequence[Trajectory]]) -> bytes:
    """Per level, every trial's poses and commands, NaN past a trial's last step, as a ``.npz``.

    Keys per level: ``<level>/poses`` float32 (trials, S + 1, 10), ``<level>/commands`` float32
    (trials, S, 10) and ``<level>/steps`` int64 (trials,), S the level's longest trial in steps; row i
    is trial i of ``results.json``'s records. `read_trajectories` reads it back.
    """
    arrays: dict[str, np.ndarray] = {}
    for level, trials in trajectories.items():
        steps = np.array([len(t.commands) for t in trials], dtype=np.int64)
        longest, dim = int(steps.max(initial=0)), trials[0].poses.shape[-1]
        poses = np.full((len(trials), longest + 1, dim), np.nan, np.float32)
        commands = np.full((len(trials), longest, dim), np.nan, np.float32)
        for i, trajectory in enumerate(trials):
            poses[i, : steps[i] + 1], commands[i, : steps[i]] = trajectory.poses, trajectory.commands
        arrays |= {f"{level}/poses": poses, f"{level}/commands": commands, f"{level}/steps": steps}
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def read_trajectories(path: str | Path) -> dict[str, list[Trajectory]]:
    """A report's ``trajectories.npz`` (or its folder) -> level -> one `Trajectory` per trial."""
    path = Path(path)
    path = path / TRAJECTORIES if path.is_dir() else path
    with np.load(path, allow_pickle=False) as data:
        levels = dict.fromkeys(key.rpartition("/")[0] for key in data.files)
        return {
            level: [
                Trajectory(poses[: n + 1], commands[:n])
                for poses, commands, n in zip(
                    data[f"{level}/poses"], data[f"{level}/commands"], data[f"{level}/steps"], strict=True
                )
            ]
            for level in levels
        }


def results_csv(results: Mapping[str, Any]) -> str:
    """One row per level: trials, the success rate of every stage, completions, numeric task extras."""
    stages = results["stages"]
    levels = results["levels"]
    extras = sorted({k for lvl in levels.values() for k in lvl["task_info_mean"]})
    given = [k for k in extras if not k.endswith("_total")]  # a total is the same over any subset
    header = ["level", "trials", *stages, "completed", *extras, *[f"{k}_given_grasp" for k in given]]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for name, level in levels.items():
        writer.writerow(
            [name, level["trials"], *[f"{results['success_rate'][name][s]:.4f}" for s in stages],
             level["completed"], *[_cell(level["task_info_mean"].get(k)) for k in extras],
             *[_cell(level["task_info_mean_given_grasp"].get(k)) for k in given]]
        )  # fmt: skip
    return buffer.getvalue()


def format_table(results: Mapping[str, Any]) -> str:
    """A plain-text table of the stage success rates, one row per level (for the terminal)."""
    stages = results["stages"]
    width = max(8, *(len(n) + 2 for n in results["levels"]))
    lines = [f"{'level':<{width}}" + "".join(f"{s:>10}" for s in stages) + f"{'completed':>12}"]
    for name, level in results["levels"].items():
        rates = "".join(f"{results['success_rate'][name][s]:>10.2f}" for s in stages)
        lines.append(f"{name:<{width}}{rates}{level['completed']:>8}/{level['trials']}")
    return "\n".join(lines)


def level_video(
    frames: Sequence[VideoFrame], level: str, record: TrialRecord, stride: int
) -> tuple[bytes, str]:
    """Caption each frame with the level, the time and the stages reached by then, then encode."""
    composed = []
    for frame in frames:
        reached = [s for s, at in record.first_reached.items() if at is not None and at <= frame.step]
        caption = f"{level}  t={frame.step / CONTROL_HZ:4.1f}s  {' > '.join(reached)}"
        composed.append(compose(frame.images, caption))
    return encode_video(composed, fps=CONTROL_HZ / stride)


def _cell(value: float | None) -> str:
    return "" if value is None else f"{value:.4f}"
