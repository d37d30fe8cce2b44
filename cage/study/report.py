"""`cage study report`: a study's table rebuilt from MLflow alone, laid out like the paper's tables.

Rows are members (in study order), columns are stages grouped by level; one table per task. Written as
markdown, CSV and a PNG figure, and attached to the study's parent run under ``report/``.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path

from cage import tracking
from cage.study.runner import (
    DONE,
    LEVELS,
    MEMBERS,
    PRESET_DESCRIPTION,
    STAGES,
    STATUS,
    StudyError,
    experiment_name,
    find_parent,
    member_runs,
)
from cage.utils import write_atomic

REPORT_FILES = ("table.md", "table.csv", "table.png")


@dataclass
class TaskTable:
    """Success rates of one task: ``cells[member][(level, stage)]`` (None: not evaluated)."""

    task: str
    levels: list[str]
    stages: list[str]
    rows: list[tuple[str, str]] = field(default_factory=list)  # (member, label)
    cells: dict[str, dict[tuple[str, str], float | None]] = field(default_factory=dict)
    run_ids: dict[str, str] = field(default_factory=dict)


def study_tables(client, experiment_id: str, parent) -> list[TaskTable]:
    """The tables of a parent run's finished members, from their tags and ``eval/...`` metrics."""
    members, levels, stage_filter = (
        [v for v in parent.data.tags.get(key, "").split(",") if v] for key in (MEMBERS, LEVELS, STAGES)
    )
    runs = member_runs(client, experiment_id, parent.info.run_id, finished=True)
    tables: dict[str, TaskTable] = {}
    for member in members:
        run = runs.get(member)
        if run is None or run.data.tags.get(STATUS) != DONE:
            continue
        tags, metrics = run.data.tags, run.data.metrics
        task = tags.get(f"{tracking.TAG}task", "")
        stages = stage_filter or [s for s in tags.get(STAGES, "").split(",") if s]
        table = tables.setdefault(task, TaskTable(task, levels, stages))
        table.rows.append((member, tags.get(f"{tracking.TAG}label", member)))
        table.run_ids[member] = run.info.run_id
        table.cells[member] = {
            (level, stage): metrics.get(tracking.metric_key("eval", task, level, stage))
            for level in levels
            for stage in table.stages
        }
    return list(tables.values())


def to_markdown(
    tables: list[TaskTable], title: str, preset_description: str = "", unfinished: list[str] | None = None
) -> str:
    lines = [f"# {title}", ""]
    if preset_description:  # at the cpu preset, say, the "DINOv2" rows hold a keypoint CNN
        lines += [f"Preset: {preset_description}.", ""]
    if unfinished:  # a study run in shares, or stopped: its table is not whole yet
        lines += [f"Not finished yet: {', '.join(unfinished)}.", ""]
    for table in tables:
        lines += [f"## {table.task}", ""]
        header = ["member"] + [f"{lvl} {stage}" for lvl in table.levels for stage in table.stages]
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "---|" * len(header))
        for member, label in table.rows:
            cells = [_fmt(table.cells[member][(lvl, s)]) for lvl in table.levels for s in table.stages]
            lines.append("| " + " | ".join([label, *cells]) + " |")
        lines.append("")
    return "\n".join(lines)


def to_csv(tables: list[TaskTable]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["task", "member", "label", "run_id", "level", "stage", "success_rate"])
    for table in tables:
        for member, label in table.rows:
            for level in table.levels:
                for stage in table.stages:
                    value = table.cells[member][(level, stage)]
                    writer.writerow(
                        [
                            table.task,
                            member,
                            label,
                            table.run_ids[member],
                            level,
                            stage,
                            "" if value is None else f"{value:.4f}",
                        ]
                    )
    return buffer.getvalue()


def to_figure(tables: list[TaskTable], title: str) -> bytes:
    """One heat-map table per task: stage columns grouped under their level, rates written in the cells."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    heights = [max(len(t.rows), 1) * 0.45 + 1.2 for t in tables] or [1.5]
    width = max([len(t.levels) * len(t.stages) * 0.75 + 3.2 for t in tables] or [6])
    fig, axes = plt.subplots(len(heights), 1, figsize=(width, sum(heights)), squeeze=False,
                             gridspec_kw={"height_ratios": heights})  # fmt: skip
    for ax, table in zip(axes[:, 0], tables, strict=False):
        columns = [(lvl, s) for lvl in table.levels for s in table.stages]
        values = np.array(
            [
                [np.nan if table.cells[m][c] is None else table.cells[m][c] for c in columns]
                for m, _ in table.rows
            ]
        ).reshape(len(table.rows), len(columns))
        ax.imshow(np.ma.masked_invalid(values), cmap="Greens", vmin=0, vmax=1.25, aspect="auto")
        for i in range(values.shape[0]):
            for j in range(values.shape[1]):
                ax.text(
                    j,
                    i,
                    "–" if np.isnan(values[i, j]) else f"{values[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=9,
                )
        ax.set_yticks(range(len(table.rows)), [label for _, label in table.rows])
        ax.set_xticks(range(len(columns)), [s for _, s in columns], fontsize=8)
        ax.xaxis.tick_top()  # stage names under their level, as the paper's two header rows
        ax.tick_params(length=0)
        n = len(table.stages)
        for k, level in enumerate(table.levels):
            ax.text(k * n + (n - 1) / 2, -1.0, level, ha="center", va="bottom", fontweight="bold")
            if k:
                ax.axvline(k * n - 0.5, color="white", linewidth=3)
        ax.set_title(table.task, loc="left", pad=34)
        for spine in ax.spines.values():
            spine.set_visible(False)
    fig.suptitle(title)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    plt.close(fig)
    return buffer.getvalue()


def report_study(
    name: str,
    preset: str = "cpu",
    out: str | Path = "outputs/studies",
    tracking_uri: str | None = None,
) -> Path:
    """Rebuild study ``name``'s tables from MLflow alone, write them to ``<out>/<study>/<preset>/report``
    and attach them to the parent run.

    Args:
        name: the study.
        preset: the preset it ran at.
        out: where `cage study run` put its outputs.
        tracking_uri: MLflow store (default: ``MLFLOW_TRACKING_URI``, else ``sqlite:///mlflow.db``).
    """
    from mlflow import MlflowClient

    uri = tracking_uri or tracking.default_tracking_uri()
    tracking.check_tracking_uri(uri)
    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name(experiment_name(name))
    parent = find_parent(client, experiment.experiment_id, name, preset) if experiment else None
    if parent is None:
        raise StudyError(
            f"no runs of study {name!r} at preset {preset!r} in {uri}; "
            f"run `cage study run {name} --preset {preset}`"
        )
    tables = study_tables(client, experiment.experiment_id, parent)
    missing = [
        m for m in parent.data.tags.get(MEMBERS, "").split(",") if m and not any(m in t.cells for t in tables)
    ]
    title = f"Study {name} ({preset}): success rates per level and stage"
    folder = Path(out) / name / preset / "report"
    folder.mkdir(parents=True, exist_ok=True)
    description = parent.data.tags.get(PRESET_DESCRIPTION, "")
    files = {
        "table.md": to_markdown(tables, title, description, missing).encode(),
        "table.csv": to_csv(tables).encode(),
        "table.png": to_figure(tables, title),
    }
    for filename, data in files.items():
        write_atomic(folder / filename, data)
    client.log_artifacts(parent.info.run_id, str(folder), artifact_path="report")
    print(files["table.md"].decode())
    print(f"report: {folder} (and artifacts 'report/' of MLflow run {parent.info.run_id})")
    return folder


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}"
