"""Figures of an evaluation: stage-wise success per level, the map of evaluation positions, every trial's
path and grasp, learning curves, open-loop replays.

Built on matplotlib's object-oriented API with the Agg canvas, so nothing touches pyplot's global
state or needs a display. Each function returns PNG bytes (the caller writes them atomically).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from cage.data.actions import rot6d_to_matrix, rotation_angle
from cage.evaluation.grasps import attempt_outcome
from cage.utils import figure_png

STAGE_COLORS = ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3")


def plot_results(results: Mapping[str, Any]) -> bytes:
    """Grouped bars: levels on x, one bar per stage, the success rate with k/n on top.

    Numeric task extras (e.g. balls in the bowl) get a second panel: the mean over all trials and
    over the trials with a successful grasp (the paper's "# ball" and "# ball (g)").

    Args:
        results: the ``results.json`` document.
    """
    levels, stages = list(results["levels"]), list(results["stages"])
    extras = _extra_metrics(results)
    size = (max(6.0, 1.6 + 1.3 * len(levels)), 3.6 * (1 + bool(extras)))  # inches; room for title and legend
    figure = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1 + bool(extras), 1, squeeze=False)[:, 0]

    width = 0.8 / len(stages)
    x = np.arange(len(levels))
    for s, stage in enumerate(stages):
        rates = [results["success_rate"][level][stage] for level in levels]
        bars = axes[0].bar(
            x + (s - (len(stages) - 1) / 2) * width, rates, width, label=stage, color=_color(s)
        )
        counts = [f"{results['levels'][level]['successes'][stage]}/{results['levels'][level]['trials']}"
                  for level in levels]  # fmt: skip
        axes[0].bar_label(bars, counts, fontsize=7, padding=1)
    axes[0].set(
        xticks=x, xticklabels=levels, ylim=(0, 1.25), yticks=np.linspace(0, 1, 6), ylabel="success rate",
        title=f"{results['task']}: stage-wise success ({results['policy']['name']})",
    )  # fmt: skip
    # Above the k/n labels of full bars, inside the headroom of the axis.
    axes[0].legend(ncols=len(stages), loc="upper center", fontsize=8, frameon=False)
    axes[0].grid(axis="y", alpha=0.3)

    if extras:
        ax = axes[1]
        for e, (label, values, _) in enumerate(extras):
            offset = (e - (len(extras) - 1) / 2) * (0.8 / len(extras))
            shown = [np.nan if v is None else v for v in values]
            bars = ax.bar(x + offset, shown, 0.8 / len(extras), label=label, color=_color(e + len(stages)))
            ax.bar_label(bars, ["-" if v is None else f"{v:.3g}" for v in values], fontsize=7, padding=1)
        # Up to the known total (10 balls) when there is one; headroom for the legend either way.
        top = max((t for _, _, t in extras if t), default=None) or ax.get_ylim()[1]
        ax.set(xticks=x, xticklabels=levels, ylim=(0, 1.25 * top), ylabel="mean per trial")
        ax.set_title("task completion")
        ax.legend(ncols=len(extras), loc="upper center", fontsize=8, frameon=False)
        ax.grid(axis="y", alpha=0.3)
    return figure_png(figure)


def plot_positions(document: Mapping[str, Any]) -> bytes:
    """Top-down maps of the evaluation positions: regions, clearance circles, yaw ticks.

    One object: a single map with every trial numbered (the paper's Fig. "Evaluation Initialization").
    Several objects: one small map per trial, since layouts drawn over each other cannot be read.

    Args:
        document: a positions document (`cage.evaluation.positions.positions_document`).
    """
    objects, positions = list(document["regions"]), document["positions"]
    origin = f"seed {document['seed']}" if document.get("seed") is not None else "recorded starts"
    if split := (document.get("source") or {}).get("split"):
        origin = f"starts of the {split} demonstrations"
    title = f"{document['task']}: {len(positions)} evaluation positions ({origin})"
    if len(objects) == 1:
        figure = Figure(figsize=(7.0, 5.0), layout="constrained")
        FigureCanvasAgg(figure)
        ax = figure.subplots()
        _draw_layout(ax, document, positions, labels=True)
        ax.set(xlabel="x (m), robot base frame", ylabel="y (m)", title=title)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        return figure_png(figure)
    columns = min(5, len(positions))
    rows = math.ceil(len(positions) / columns)
    figure = Figure(figsize=(2.2 * columns, 2.4 * rows + 0.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, columns, squeeze=False, sharex=True, sharey=True).ravel()
    for trial, ax in enumerate(axes):
        if trial >= len(positions):
            ax.set_axis_off()
            continue
        _draw_layout(ax, document, [positions[trial]], labels=False)
        ax.set_title(f"trial {trial}", fontsize=8)
        ax.tick_params(labelsize=6)
    figure.suptitle(title, fontsize=10)
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncols=len(objects), fontsize=8, frameon=False)
    return figure_png(figure)


REFERENCE_STYLE = {"color": "black", "lw": 0.6, "alpha": 0.45, "ls": "--"}  # the expert's paths


def plot_trajectories(
    results: Mapping[str, Any],
    trajectories: Mapping[str, Sequence[Any]],
    references: Mapping[str, Sequence[Any]] | None = None,
) -> bytes:
    """Every trial's observed TCP path, a row per level: the top view, the height, the rotation from the
    start pose and the gripper width over control steps, coloured by the furthest stage the trial reached,
    over the reference's paths (thin, black, dashed) where there are any.

    Args:
        results: the evaluation's ``results.json`` content (its stages and per-level records).
        trajectories: level -> one `Trajectory` per record, in trial order.
        references: level -> one `Trajectory` per record: what the task's expert does from its position.
    """
    stages, levels = list(results["stages"]), [level for level in results["levels"] if level in trajectories]
    colors = ["#9a9a9a", *(_color(i) for i in range(len(stages)))]  # reached nothing, then each stage
    figure = Figure(figsize=(13.0, 0.6 + 2.5 * len(levels)), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(levels), 4, squeeze=False)
    for row, level in zip(axes, levels, strict=True):
        records = results["levels"][level]["records"]
        for reference in (references or {}).get(level, []):
            poses, steps = np.asarray(reference.poses), np.arange(len(reference.poses))
            row[0].plot(poses[:, 0], poses[:, 1], **REFERENCE_STYLE)
            row[1].plot(steps, poses[:, 2], **REFERENCE_STYLE)
            row[2].plot(steps, np.degrees(_angle_from_start(poses[:, 3:9])), **REFERENCE_STYLE)
            row[3].plot(steps, poses[:, 9], **REFERENCE_STYLE)
        for record, trajectory in zip(records, trajectories[level], strict=True):
            furthest = max((i + 1 for i, s in enumerate(stages) if record["stages"].get(s)), default=0)
            poses, style = np.asarray(trajectory.poses), {"color": colors[furthest], "lw": 0.9, "alpha": 0.8}
            steps = np.arange(len(poses))
            row[0].plot(poses[:, 0], poses[:, 1], **style)
            row[0].plot(poses[-1:, 0], poses[-1:, 1], "o", ms=3, color=colors[furthest])
            row[1].plot(steps, poses[:, 2], **style)
            row[2].plot(steps, np.degrees(_angle_from_start(poses[:, 3:9])), **style)
            row[3].plot(steps, poses[:, 9], **style)
        row[0].set_aspect("equal", adjustable="datalim")
        for ax, label in zip(row, ("y (m)", "z (m)", "rotation from start (deg)", "width (m)"), strict=True):
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        row[0].set_title(f"{level}: top view (end: dot)", fontsize=9, loc="left")
    axes[-1][0].set_xlabel("x (m)")
    for ax in axes[-1][1:]:
        ax.set_xlabel("control step")
    for furthest, label in enumerate(["reached nothing", *stages]):
        axes[0][3].plot([], [], color=colors[furthest], label=label)
    if references:
        axes[0][3].plot([], [], **REFERENCE_STYLE, label="expert, same start")
    axes[0][3].legend(title="furthest stage", fontsize=7, title_fontsize=7, loc="best")
    figure.suptitle(f"{results['task']}: every trial's TCP path ({results['policy']['name']})")
    return figure_png(figure)


ATTEMPT_STYLES = {  # outcome -> (marker, colour, legend label)
    "grasped": ("o", "#55a868", "grasped (first close)"),
    "missed": ("x", "#c44e52", "missed (first close)"),
    "never_closed": ("^", "#9a9a9a", "never closed (came down)"),
}


def plot_grasp_attempts(results: Mapping[str, Any]) -> bytes:
    """A column per level: where the TCP was, relative to the object's start, when the gripper first
    closed (a trial that never closed: where it came down), top view in the object's frame above and
    height below, by outcome (`cage.evaluation.grasps`).

    Args:
        results: a ``results.json`` document with ``grasp_attempt`` in its records.
    """
    levels = [name for name, level in results["levels"].items() if "grasp_attempts" in level]
    figure = Figure(figsize=(max(6.0, 3.0 * len(levels)), 6.0), layout="constrained")
    FigureCanvasAgg(figure)
    # Shared scales: levels (or policies) side by side compare at a glance.
    axes = figure.subplots(2, len(levels), squeeze=False, height_ratios=(3, 2), sharex="row", sharey="row")
    for column, level in enumerate(levels):
        top, side = axes[0][column], axes[1][column]
        records = [r for r in results["levels"][level]["records"] if r.get("grasp_attempt")]
        for x, (outcome, (marker, color, label)) in enumerate(ATTEMPT_STYLES.items()):
            chosen = [r["grasp_attempt"] for r in records if attempt_outcome(r) == outcome]
            offsets = 100 * np.array([a["offset"] for a in chosen]).reshape(-1, 2)
            heights = 100 * np.array([a["height"] for a in chosen])
            top.scatter(offsets[:, 0], offsets[:, 1], marker=marker, color=color, s=22, label=label)
            spread = np.linspace(-0.25, 0.25, len(heights)) if len(heights) > 1 else np.zeros(len(heights))
            side.scatter(x + spread, heights, marker=marker, color=color, s=22)
        counts = results["levels"][level]["grasp_attempts"]
        top.set_title(
            f"{level}\n{counts['grasped']['trials']} grasped, {counts['missed']['trials']} missed, "
            f"{counts['never_closed']['trials']} never closed",
            fontsize=9,
        )
        top.axhline(0, color="k", lw=0.5)
        top.axvline(0, color="k", lw=0.5)
        top.set_aspect("equal", adjustable="box")
        top.set_xlabel("along the object's x (cm)")
        side.set_xticks(range(len(ATTEMPT_STYLES)), [name.replace("_", " ") for name in ATTEMPT_STYLES])
        for ax in (top, side):
            ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("along the object's y (cm)")
    axes[1][0].set_ylabel("TCP height (cm)")
    axes[0][-1].legend(fontsize=7, loc="best")
    figure.suptitle(f"{results['task']}: the gripper at each trial's grasp ({results['policy']['name']})")
    return figure_png(figure)


def _angle_from_start(rot6d: np.ndarray) -> np.ndarray:
    """(T, 6) rotations (the first two rows of each matrix) -> (T,) angle (rad) from the first."""
    matrices = rot6d_to_matrix(torch.from_numpy(np.asarray(rot6d, np.float64)))
    return rotation_angle(matrices[:1], matrices).numpy()


def plot_curve(document: Mapping[str, Any]) -> bytes:
    """A learning curve (``curve.json``): success of each stage against training steps."""
    points = document["points"]
    steps = [p["global_step"] for p in points]
    figure = Figure(figsize=(6.4, 3.8), layout="constrained")
    FigureCanvasAgg(figure)
    ax = figure.subplots()
    for s, stage in enumerate(document["stages"]):
        rates = [p["success_rate"][stage] for p in points]
        ax.plot(steps, rates, marker="o", color=STAGE_COLORS[s % len(STAGE_COLORS)], label=stage)
    ax.set_ylim(-0.04, 1.04)
    ax.set_xlim(left=0)
    ax.set_xlabel("training step")
    ax.set_ylabel(f"success at {document['level']}")
    ax.set_title(f"{document['task']}: {document['trials']} trials per checkpoint")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    return figure_png(figure)


def plot_replay(replay: Any, title: str, every: int = 4) -> bytes:
    """Open-loop replay of one episode (`EpisodeReplay`): the demonstrated x, y, z and width over time,
    with the chunk the policy sampled at every ``every``-th frame drawn from that frame on."""
    num_frames, horizon = replay.predicted.shape[:2]
    figure = Figure(figsize=(9.0, 5.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 2, sharex=True).flatten()
    for ax, (dim, label) in zip(
        axes, ((0, "x (m)"), (1, "y (m)"), (2, "z (m)"), (9, "width (m)")), strict=True
    ):
        ax.plot(
            np.arange(num_frames), replay.demonstrated[:, 0, dim], color="black", lw=1.5, label="demonstrated"
        )
        for t in range(0, num_frames, every):
            steps = np.arange(t, t + horizon)
            ax.plot(steps, replay.predicted[t, :, dim], color=STAGE_COLORS[0], lw=0.8, alpha=0.7,
                    label="sampled chunks" if t == 0 else None)  # fmt: skip
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("frame")
    axes[0].legend(loc="best", fontsize=8)
    figure.suptitle(
        f"{title}: chunks {replay.xyz_error * 100:.1f} cm from the demonstration, holding still "
        f"{replay.hold_error * 100:.1f} cm"
    )
    return figure_png(figure)


def _draw_layout(ax: Any, document: Mapping[str, Any], positions: list[dict], labels: bool) -> None:
    """Regions (dashed), and per position a clearance circle and a yaw tick for every object."""
    for o, name in enumerate(document["regions"]):
        color = _color(o)
        x_min, x_max, y_min, y_max = document["regions"][name]
        ax.add_patch(Rectangle((x_min, y_min), x_max - x_min, y_max - y_min, fill=False, ls="--", ec=color))
        radius = document["object_radius"][name]
        for trial, position in enumerate(positions):
            (x, y), yaw = position["objects"][name]["xy"], position["objects"][name]["yaw"]
            ax.add_patch(Circle((x, y), radius, fill=not labels, fc=color, ec=color, alpha=0.5))
            ax.plot([x, x + radius * math.cos(yaw)], [y, y + radius * math.sin(yaw)], color=color, lw=1)
            if labels:
                ax.annotate(str(trial), (x, y), ha="center", va="center", fontsize=7)
        ax.plot([], [], "s", color=color, alpha=0.5, label=f"{name} (r = {radius * 100:.1f} cm)")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.grid(alpha=0.3)


def _extra_metrics(results: Mapping[str, Any]) -> list[tuple[str, list[float | None], float | None]]:
    """(legend label, value per level, y-axis top) for each numeric task extra.

    A key ``<prefix>_total`` (e.g. ``balls_total`` beside ``balls_in_bowl``) is not plotted itself:
    it sets the axis top of the metrics that share its prefix.
    """
    levels = list(results["levels"].values())
    names = [n for n in (levels[0]["task_info_mean"] if levels else {}) if not n.endswith("_total")]
    metrics = []
    for name in names:
        total_key = f"{name.split('_')[0]}_total"
        top = max((lvl["task_info_mean"].get(total_key) or 0 for lvl in levels), default=0) or None
        metrics.append((name, [lvl["task_info_mean"].get(name) for lvl in levels], top))
        given = [lvl["task_info_mean_given_grasp"].get(name) for lvl in levels]
        if any(g is not None for g in given):
            metrics.append((f"{name} (grasped)", given, top))
    return metrics


def _color(index: int) -> str:
    return STAGE_COLORS[index % len(STAGE_COLORS)]
