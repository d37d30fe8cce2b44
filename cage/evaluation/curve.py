"""The learning curve of a run: closed-loop success of its kept checkpoints against training steps.

A validation loss says little about closed-loop success. `learning_curve` exports every checkpoint that a
run kept along the way (``ModelCheckpoint(every_n_epochs=N, save_top_k=-1)``; ``best`` and ``last`` are
left out, they repeat a kept step), plus the run's final policy where it is newer than them (a run
that ``max_time`` cut short), and evaluates each at one level with a few trials, on the same positions
and seeds. It writes into ``out``:

- ``curve.json``: one point per checkpoint (global step, epoch, stage -> success rate, k / n);
- ``curve.png``: success of each stage against training steps;
- ``step-<N>/``: each checkpoint's evaluation report.

When the run was tracked, each evaluation is logged on it at its step (``eval/<task>/<level>/<stage>``
charts as a curve in ``mlflow ui``) and the figure goes to its artifacts under ``curve/``; the point at
the final policy's step is not, as that step's metrics and report are the final evaluation's
(``cage evaluate``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from cage import tracking
from cage.constants import ENSEMBLE_HORIZON, INFERENCE_INTERVAL, InferencePrecision
from cage.evaluation.closed_loop import evaluate
from cage.evaluation.plots import plot_curve
from cage.utils import refuse_to_replace, write_atomic

SKIPPED_CHECKPOINTS = ("best", "last")  # file stems of the run's other ModelCheckpoint files
FINAL_POLICY = "policy"  # the folder `cage fit` exports at its end, inside the run folder


def kept_checkpoints(run: str | Path) -> list[Path]:
    """The ``.ckpt`` files a run kept along the way (``RUN/checkpoints``, without best and last).

    Raises:
        FileNotFoundError: no such folder, or no checkpoint in it besides best and last.
    """
    folder = Path(run) / "checkpoints"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} does not exist: --run takes a run folder of `cage fit`")
    # Lightning names a repeated file "last-v1.ckpt"
    files = sorted(p for p in folder.glob("*.ckpt") if p.stem.split("-v")[0] not in SKIPPED_CHECKPOINTS)
    if not files:
        raise FileNotFoundError(
            f"{folder}: no checkpoints kept along the run (only best / last); keep them with a "
            "ModelCheckpoint(every_n_epochs=N, save_top_k=-1), as experiments/presets/cpu_cnn.yaml does"
        )
    return files


def learning_curve(
    run: str | Path,
    task: str,
    trials: int = 6,
    level: str = "L0",
    levels: str = "default",
    out: str | Path | None = None,
    seed: int = 0,
    device: str = "cpu",
    max_steps: int | None = None,
    inference_interval: int = INFERENCE_INTERVAL,
    ensemble_horizon: int = ENSEMBLE_HORIZON,
    track: bool = True,
    precision: InferencePrecision = "32-true",
    overwrite: bool = False,
) -> dict[str, Any]:
    """Evaluate every kept checkpoint of a run at one level; write the curve.

    Args:
        run: a run folder of ``cage fit`` (``RUN/checkpoints/*.ckpt``).
        task: the simulator task.
        trials: trials per checkpoint (a few: the curve shows the trend, `evaluate` the final numbers).
        level: the level to run (the training scene: L0).
        levels: the levels file that defines ``level``.
        out: output folder (default: ``RUN/curve``).
        seed: evaluation seed (the same positions and noise at every checkpoint).
        device: torch device of the policies.
        max_steps: cut episodes after this many control steps (default: the task's).
        inference_interval: control steps between two predictions (official: 4), as `evaluate`'s.
        ensemble_horizon: leading steps of each chunk in the temporal ensemble, as `evaluate`'s.
        track: log each evaluation and the figure on the run (when it was tracked).
        precision: "32-true" or "bf16-mixed", as `evaluate`'s.
        overwrite: replace the curve already in ``out``, its points' reports too (checked before anything
            runs).

    Returns:
        The ``curve.json`` document.
    """
    from cage.policies.checkpoint import export_checkpoint

    if trials < 1:
        raise ValueError(f"need trials >= 1, got {trials=}")
    checkpoints = kept_checkpoints(run)
    out = Path(out) if out is not None else Path(run) / "curve"
    refuse_to_replace(out / "curve.json", overwrite, "a learning curve")
    points = []
    folders = []  # (policy folder, where it came from, its training.json)
    for ckpt in checkpoints:
        folder = export_checkpoint(ckpt)
        folders.append((folder, str(ckpt), tracking.read_training_state(folder)))
    final = Path(run) / FINAL_POLICY
    last_kept = max(state["global_step"] for _, _, state in folders)
    final_state = tracking.read_training_state(final)
    final_step = None if final_state is None else final_state["global_step"]
    if final_state is not None and final_step > last_kept:  # a run cut by max_time: after its last kept epoch
        folders.append((final, str(final), final_state))
    for _, _, state in folders:  # before anything runs: a curve is replaced whole or not at all
        refuse_to_replace(out / f"step-{state['global_step']}" / "results.json", overwrite, "a curve's point")
    references = [tracking.read_run_reference(folder) if track else None for folder, _, _ in folders]
    for uri in {r.tracking_uri for r in references if r is not None}:
        tracking.check_tracking_uri(uri)
    for (folder, source, state), reference in zip(folders, references, strict=True):
        step = state["global_step"]
        results = evaluate(
            folder, task, levels=levels, level_names=[level], trials=trials,
            out=out / f"step-{step}", seed=seed, video=False, device=device, max_steps=max_steps,
            inference_interval=inference_interval, ensemble_horizon=ensemble_horizon, precision=precision,
            overwrite=overwrite,
        )  # fmt: skip
        # The final policy's step belongs to its own evaluation (`cage evaluate`, more trials, every level):
        # a curve point logged there would replace the run's metrics at that step, or its report.
        if reference is not None and step != final_step:
            tracking.log_evaluation(reference, results, out / f"step-{step}", state)
        points.append(
            {
                "global_step": step,
                "epoch": state.get("epoch"),
                "checkpoint": source,
                "success_rate": results["success_rate"][level],
                "successes": results["levels"][level]["successes"],
            }
        )
    points.sort(key=lambda p: p["global_step"])
    document = {
        "task": task,
        "level": level,
        "levels_file": str(levels),
        "trials": trials,
        "seed": seed,
        "inference_interval": inference_interval,
        "ensemble_horizon": ensemble_horizon,
        "stages": list(results["stages"]),
        "points": points,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "curve.json", json.dumps(document, indent=2).encode())
    write_atomic(out / "curve.png", plot_curve(document))
    reference = references[-1]  # every folder's is the run's
    if reference is not None:
        reference.client().log_artifact(reference.run_id, str(out / "curve.png"), artifact_path="curve")
        reference.client().log_artifact(reference.run_id, str(out / "curve.json"), artifact_path="curve")
    return document


def format_curve(document: Mapping[str, Any]) -> str:
    """The curve as a plain-text table (step, epoch, one column per stage)."""
    stages = document["stages"]
    lines = [f"{'step':>8} {'epoch':>6} " + " ".join(f"{s:>8}" for s in stages)]
    for p in document["points"]:
        cells = " ".join(f"{p['success_rate'][s]:>8.2f}" for s in stages)
        lines.append(f"{p['global_step']:>8} {p['epoch']!s:>6} {cells}")
    return "\n".join(lines)
