"""The ``results.json`` document of an evaluation: per level, stage-wise success, task extras, every trial.

`cage.evaluation.closed_loop` runs the trials and writes the report's files; `build_results` is the schema.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from cage.evaluation.control import Policy, PostProcess
from cage.evaluation.positions import TaskLayout
from cage.evaluation.records import TrialRecord, jsonable
from cage.evaluation.rollout import RolloutConfig

FORMAT_VERSION = 1


class EvaluationSpec(TaskLayout, Protocol):
    """A task as the evaluation sees it (``cage.sim.TaskSpec`` provides it): layout, stages, length."""

    stages: Sequence[str]
    max_steps: int


def build_results(
    spec: EvaluationSpec,
    records: Mapping[str, Sequence[TrialRecord]],
    config: RolloutConfig,
    policy: Policy,
    seed: int,
    wall_s: float,
    levels: Mapping[str, Any] | None = None,
    settings: Mapping[str, Any] | None = None,
    policy_info: Mapping[str, Any] | None = None,
    postprocess: PostProcess | None = None,
) -> dict[str, Any]:
    """The ``results.json`` document (format_version 1).

    Keys:
        ``task``, ``stages`` (in order), ``policy`` (name, class, cameras, horizons, folder),
        ``settings`` (trials, seed, rollout config, post-processing, levels file, image size, device),
        ``success_rate``: level -> stage -> fraction of trials that reached the stage,
        ``levels``: level -> {``trials``, ``successes`` (stage -> count), ``completed`` (trials with
        every stage), ``task_info_mean`` (numeric task extra -> mean over trials),
        ``task_info_mean_given_grasp`` (the same over trials that reached "grasp"; null where none
        did; for dumping this is the paper's "# ball (g)"), ``mean_steps``, ``level`` (its
        description), ``records`` (one `TrialRecord` per trial)},
        ``timing``: wall, inference and environment seconds, predictions, ms per prediction,
        ``artifacts``: file names relative to the output folder.
    """
    stages = list(spec.stages)
    success_rate, per_level = {}, {}
    for name, level_records in records.items():
        n = len(level_records)
        successes = {s: sum(bool(r.stages.get(s)) for r in level_records) for s in stages}
        means = _numeric_means(level_records)
        grasped = [r for r in level_records if r.stages.get("grasp")]
        success_rate[name] = {s: successes[s] / n for s in stages}
        per_level[name] = {
            "trials": n,
            "successes": successes,
            "completed": sum(r.success for r in level_records),
            "task_info_mean": means,
            "task_info_mean_given_grasp": _numeric_means(grasped, keys=means) if "grasp" in stages else {},
            "mean_steps": float(np.mean([r.steps for r in level_records])),
            "level": _describe(levels[name]) if levels is not None else name,
            "records": [r.to_json() for r in level_records],
        }
    every = [r for level_records in records.values() for r in level_records]
    predictions = sum(r.predictions for r in every)
    inference_s = sum(r.inference_s for r in every)
    return jsonable(
        {
            "format_version": FORMAT_VERSION,
            "task": spec.name,
            "stages": stages,
            "policy": {
                "name": type(policy).__name__,
                "class": f"{type(policy).__module__}.{type(policy).__qualname__}",
                "cameras": list(policy.cameras),
                "obs_horizon": policy.obs_horizon,
                "action_horizon": policy.action_horizon,
                **(policy_info or {}),
            },
            "settings": {
                "trials": max((len(r) for r in records.values()), default=0),
                "seed": seed,
                "rollout": dataclasses.asdict(config),
                "postprocess": dataclasses.asdict(postprocess) if postprocess is not None else None,
                **(settings or {}),
            },
            "success_rate": success_rate,
            "levels": per_level,
            "timing": {
                "wall_s": wall_s,
                "inference_s": inference_s,
                "env_s": sum(r.env_s for r in every),
                "predictions": predictions,
                "ms_per_prediction": 1000 * inference_s / max(predictions, 1),
                "steps": sum(r.steps for r in every),
            },
            "artifacts": {
                "csv": "results.csv",
                "plot": "results.png",
                "positions": "positions.json",
                "positions_plot": "positions.png",
                "videos": {},
            },
        }
    )


def _numeric_means(
    records: Sequence[TrialRecord], keys: Sequence[str] | None = None
) -> dict[str, float | None]:
    """Mean of each numeric task extra (booleans excluded) over the records; None where none has it."""
    if keys is None:
        keys = sorted({k for r in records for k, v in r.task_info.items() if _is_number(v)})
    means = {}
    for key in keys:
        values = [r.task_info[key] for r in records if _is_number(r.task_info.get(key))]
        means[key] = float(np.mean(values)) if values else None
    return means


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.number)) and not isinstance(value, (bool, np.bool_))


def _describe(level: Any) -> Any:
    """A level as JSON: its fields when it is a dataclass, else its repr."""
    if dataclasses.is_dataclass(level) and not isinstance(level, type):
        return jsonable(dataclasses.asdict(level))
    return jsonable(level) if isinstance(level, (Mapping, list, tuple, str, int, float)) else repr(level)
