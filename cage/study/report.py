"""`cage study report`: a study's table rebuilt from MLflow alone, laid out like the paper's tables.

Rows are members (in study order), columns are stages grouped by level; one table per task. A member
trained with several seeds (`cage study run --seeds`) shows their mean and standard deviation; the CSV
holds every run's rates. Written as markdown, CSV and a PNG figure, and attached to the study's parent
run under ``report/``.
"""

from __future__ import annotations

import csv
import io
import statistics
from dataclasses import dataclass, field
from pathlib import Path

from cage import tracking
from cage.study.runner import StudyError
from cage.study.runs import (
    FINGERPRINT,
    LEVELS,
    MEMBERS,
    PRESET_DESCRIPTION,
    STAGES,
    experiment_name,
    find_parent,
    member_runs,
)
from cage.utils import write_atomic

REPORT_FILES = ("table.md", "table.csv", "table.png")


@dataclass
class TaskTable:
    """Success rates of one task: ``rates[member][i][(level, stage)]`` of the member's i-th run (one run
    per seed, ``runs[member][i]`` = (seed, run id); a rate is None where it was not evaluated)."""

    task: str
    levels: list[str]
    stages: list[str]
    rows: list[tuple[str, str]] = field(default_factory=list)  # (member, label)
    runs: dict[str, list[tuple[str | None, str]]] = field(default_factory=dict)
    rates: dict[str, list[dict[tuple[str, str], float | None]]] = field(default_factory=dict)

    def cell(self, member: str, level: str, stage: str) -> tuple[float | None, float | None]:
        """(mean, standard deviation) of a member's rate over its runs; (None, None) where none has it, the
        deviation None for one run."""
        values = [v for run in self.rates[member] if (v := run[(level, stage)]) is not None]
        if not values:
            return None, None
        return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else None


def study_tables(client, experiment_id: str, parent) -> list[TaskTable]:
    """The tables of a parent run's finished members, from their tags and ``eval/...`` metrics."""
    members, levels, stage_filter = (
        [v for v in parent.data.tags.get(key, "").split(",") if v] for key in (MEMBERS, LEVELS, STAGES)
    )
    by_member: dict[str, list[tuple[str | None, object]]] = {}
    for (member, seed), run in member_runs(client, experiment_id, parent.info.run_id, finished=True).items():
        by_member.setdefault(member, []).append((seed, run))
    tables: dict[str, TaskTable] = {}
    for member in members:
        runs = sorted(by_member.get(member, []), key=lambda item: _seed_order(item[0]))
        if not runs:
            continue
        # Replicates of one config only: a forced retrain cut off after some of its seeds must not average
        # their runs with the old config's runs of the other seeds. The newest run's config is the member's.
        newest = max(runs, key=lambda item: item[1].info.start_time)[1].data.tags.get(FINGERPRINT)
        runs = [(seed, run) for seed, run in runs if run.data.tags.get(FINGERPRINT) == newest]
        tags = runs[0][1].data.tags
        task = tags.get(f"{tracking.TAG}task", "")
        stages = stage_filter or [s for s in tags.get(STAGES, "").split(",") if s]
        table = tables.setdefault(task, TaskTable(task, levels, stages))
        table.rows.append((member, tags.get(f"{tracking.TAG}label", member)))
        table.runs[member] = [(seed, run.info.run_id) for seed, run in runs]
        table.rates[member] = [
            {
                (level, stage): run.data.metrics.get(tracking.metric_key("eval", task, level, stage))
                for level in levels
                for stage in table.stages
            }
            for _, run in runs
        ]
    return list(tables.values())


def _seed_order(seed: str | None) -> tuple[int, int, str]:
    """Untagged runs first, then seeds by number."""
    if seed is None:
        return (0, 0, "")
    return (1, int(seed), "") if seed.lstrip("-").isdigit() else (2, 0, seed)


def to_markdown(
    tables: list[TaskTable], title: str, preset_description: str = "", unfinished: list[str] | None = None
) -> str:
    lines = [f"# {title}", ""]
    if preset_description:  # at the cpu preset, say, the "DINOv2" rows hold a keypoint CNN
        lines += [f"Preset: {preset_description}.", ""]
    if unfinished:  # a study run in shares, or stopped: its table is not whole yet
        lines += [f"Not finished yet: {', '.join(unfinished)}.", ""]
    if any(len(runs) > 1 for table in tables for runs in table.runs.values()):
        lines += ["Mean ± standard deviation over the seeds a row names.", ""]
    for table in tables:
        lines += [f"## {table.task}", ""]
        header = ["member"] + [f"{lvl} {stage}" for lvl in table.levels for stage in table.stages]
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "---|" * len(header))
        for member, label in table.rows:
            cells = [_fmt(*table.cell(member, lvl, s)) for lvl in table.levels for s in table.stages]
            lines.append("| " + " | ".join([_row_label(label, table.runs[member]), *cells]) + " |")
        lines.append("")
    return "\n".join(lines)


def to_csv(tables: list[TaskTable]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["task", "member", "label", "run_id", "seed", "level", "stage", "success_rate"])
    for table in tables:
        for member, label in table.rows:
            for (seed, run_id), rates in zip(table.runs[member], table.rates[member], strict=True):
                for level in table.levels:
                    for stage in table.stages:
                        value = rates[(level, stage)]
                        rate = "" if value is None else f"{value:.4f}"
                        writer.writerow([table.task, member, label, run_id, seed or "", level, stage, rate])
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
        cells = [[table.cell(m, *c) for c in columns] for m, _ in table.rows]
        values = np.array([[np.nan if mean is None else mean for mean, _ in row] for row in cells]).reshape(
            len(table.rows), len(columns)
        )
        ax.imshow(np.ma.masked_invalid(values), cmap="Greens", vmin=0, vmax=1.25, aspect="auto")
        for i, row in enumerate(cells):
            for j, (mean, spread) in enumerate(row):
                text = "–" if mean is None else f"{mean:.2f}" + ("" if spread is None else f"\n±{spread:.2f}")
                ax.text(j, i, text, ha="center", va="center", fontsize=9 if spread is None else 7)
        labels = [_row_label(label, table.runs[m]) for m, label in table.rows]
        ax.set_yticks(range(len(table.rows)), labels)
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
        m for m in parent.data.tags.get(MEMBERS, "").split(",") if m and not any(m in t.runs for t in tables)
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


def _fmt(mean: float | None, spread: float | None) -> str:
    if mean is None:
        return "–"
    return f"{mean:.2f}" if spread is None else f"{mean:.2f} ± {spread:.2f}"


def _row_label(label: str, runs: list[tuple[str | None, str]]) -> str:
    """A member's label, with its seeds where it has several runs."""
    if len(runs) < 2:
        return label
    return f"{label}, seeds {', '.join(seed or 'unrecorded' for seed, _ in runs)}"
