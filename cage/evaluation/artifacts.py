"""The files of an evaluation report, each written atomically (temporary name, then rename)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from cage.evaluation import plots
from cage.evaluation.media import compose, encode_video
from cage.evaluation.positions import to_json
from cage.evaluation.records import TrialRecord, VideoFrame
from cage.utils import safe_file_name, write_atomic

CONTROL_HZ = 10  # the simulator's control rate (one env.step = 0.1 s)


def write_report(
    out: Path,
    results: dict[str, Any],
    positions: Mapping[str, Any] | None,
    videos: Mapping[str, tuple[bytes, str]],
) -> None:
    """Write every artifact atomically, ``results.json`` last (its presence means a complete report)."""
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
    write_atomic(out / "results.csv", results_csv(results).encode())
    write_atomic(out / "results.png", plots.plot_results(results))
    write_atomic(out / "results.json", (json.dumps(results, indent=2) + "\n").encode())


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
