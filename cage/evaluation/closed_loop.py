"""Evaluate a policy in closed loop over the generalization levels of a task, and write the report.

``evaluate`` runs ``trials`` episodes per level, every level on the same evaluation positions and
the same sampling seeds (so levels and policies are compared on identical trials). The trials of a
level run in lockstep, one environment each, with their policy calls batched (`rollout_batch`). It
writes into ``out``:

- ``results.json``: the summary and every trial (schema: `cage.evaluation.report.build_results`), written
  last;
- ``results.csv``: one row per level (stage success rates, completions, task extras);
- ``results.png``: stage-wise success per level (plus task completion for tasks with extras);
- ``positions.json`` and ``positions.png``: the evaluation positions and their map;
- ``videos/<level>.mp4`` or ``.gif``: the first trial of every level, all cameras side by side;
- ``trajectories.npz`` and ``trajectories.png``: every trial's TCP path, drawn over what the task's
  scripted expert does from the same positions (``expert_trajectories.npz``) where the simulator has one.

Every file is written under a temporary name and renamed, and only after all rollouts are done: an
evaluation that fails leaves ``out`` as it was.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cage.constants import (
    ENSEMBLE_HORIZON,
    ENSEMBLE_K,
    INFERENCE_INTERVAL,
    SIMULATOR_REVISION,
    EnsembleK,
    InferencePrecision,
)
from cage.evaluation.artifacts import level_video, write_report
from cage.evaluation.control import Policy, PostProcess
from cage.evaluation.positions import check_positions, load_positions, positions_document
from cage.evaluation.recorded import RecordedFrames, recorded_image_size
from cage.evaluation.records import Trajectory, TrialRecord
from cage.evaluation.report import EvaluationSpec, build_results
from cage.evaluation.rollout import Env, RolloutConfig, rollout_batch
from cage.utils import progress_bar, refuse_to_replace, software_versions

SIM_API = ("TASKS", "TabletopEnv", "load_levels", "task_spec")  # what evaluate uses of cage.sim
PROGRESS_FORMAT = "{l_bar}{bar}| {n:.1f}/{total_fmt} trials [{elapsed}<{remaining}{postfix}]"


def evaluate(
    policy_folder: str | Path,
    task: str,
    levels: str = "default",
    trials: int = 15,
    out: str | Path | None = None,
    seed: int = 0,
    inference_interval: int = INFERENCE_INTERVAL,
    ensemble_horizon: int = ENSEMBLE_HORIZON,
    ensemble_k: EnsembleK = ENSEMBLE_K,
    video: bool = True,
    device: str = "cpu",
    level_names: Sequence[str] | str | None = None,
    max_steps: int | None = None,
    image_size: int | None = None,
    batch_size: int | None = None,
    positions: str | Path | None = None,
    precision: InferencePrecision = "32-true",
    overwrite: bool = False,
) -> dict[str, Any]:
    """Closed-loop evaluation of an exported policy in the simulator, level by level.

    Args:
        policy_folder: a folder written by ``DiffusionPolicy.save_pretrained``.
        task: a simulator task (``cage.sim.TASKS``), e.g. "transport" or "dumping".
        levels: a levels file: a name shipped with ``cage.sim`` ("default") or a path to a YAML.
        trials: episodes per level (the paper: 15).
        out: output folder (default: ``outputs/evaluation/<policy folder name>/<task>``).
        seed: seeds the evaluation positions, the environments and the policy's sampling noise.
        inference_interval: control steps between two predictions (official: 4).
        ensemble_horizon: leading steps of each predicted chunk that enter the temporal ensemble (the
            paper: 12 for CAGE and DP, all T_a = 20 for RISE); capped at the policy's T_a.
        ensemble_k: the ensemble's coefficients (translation, rotation, width), or one for all three: chunk
            i, the oldest first, weighs exp(-k * i) (official CAGE: 0.05, 0.05, -0.1; RISE's exp(-0.01 *
            age in steps) is -0.01 * inference_interval, favouring newer chunks).
        video: write a video of the first trial of every level.
        device: torch device of the policy.
        level_names: run only this level or these levels of the file (default: all, in file order).
        max_steps: cut episodes after this many control steps (default: the task's ``max_steps``).
        image_size: side of the rendered images (default: the frame size of the policy's training data,
            from the manifest in its folder; else its ``resize_size``).
        batch_size: trials run in lockstep, with one batched policy call per prediction step
            (default: all trials of a level; 1 runs them one by one).
        positions: a positions file whose first ``trials`` layouts replace the seeded evaluation
            positions: ``cage data positions`` writes the starts of a shard set's demonstrations
            (did the policy learn its own training data?); any report's ``positions.json`` also works.
        precision: float32 ("32-true") or bf16 autocast ("bf16-mixed": native on GPUs from Ampere on and
            CPUs with AVX-512 BF16 or AMX; `DiffusionPolicy.set_inference_precision`).
        overwrite: replace the report already in ``out`` (its videos of levels not run again go too).

    Returns:
        The ``results.json`` document.

    Raises:
        ValueError: an unknown task or level, a positions file of another task or with too few
            layouts, or a bad setting; nothing has run or been written then.
        FileExistsError: ``out`` holds a report and ``overwrite`` is False; nothing has run then.
    """
    # Checked before the policy loads: a bad task, level or setting fails fast.
    setup = _SimSetup.make(task, levels, level_names, trials, positions, max_steps, inference_interval,
                           ensemble_horizon, ensemble_k)  # fmt: skip
    out = Path(out) if out is not None else Path("outputs") / "evaluation" / Path(policy_folder).name / task
    refuse_to_replace(out / "results.json", overwrite, "an evaluation report")
    from cage.policies import DiffusionPolicy

    policy = DiffusionPolicy.from_pretrained(policy_folder, map_location=device)
    policy.set_inference_precision(precision)
    return setup.run(
        policy, out, trials, seed, video, batch_size, image_size, device,
        policy_info={"name": Path(policy_folder).name, "folder": str(Path(policy_folder).resolve())},
    )  # fmt: skip


def evaluate_policy(
    policy: Any,
    task: str,
    out: str | Path,
    level_names: Sequence[str] | str | None = None,
    levels: str = "default",
    trials: int = 15,
    seed: int = 0,
    inference_interval: int = INFERENCE_INTERVAL,
    ensemble_horizon: int = ENSEMBLE_HORIZON,
    ensemble_k: EnsembleK = ENSEMBLE_K,
    video: bool = True,
    max_steps: int | None = None,
    image_size: int | None = None,
    batch_size: int | None = None,
    name: str = "policy",
    precision: InferencePrecision | None = None,
) -> dict[str, Any]:
    """`evaluate` for a policy in memory (a `DiffusionPolicy` being trained, say); the same arguments.

    The policy is put in eval mode for the rollouts and left in the mode it was in; ``precision`` (None:
    the policy's own) is set for the rollouts and the policy's own set back after, which frees bf16's
    weight copies.
    """
    setup = _SimSetup.make(task, levels, level_names, trials, None, max_steps, inference_interval,
                           ensemble_horizon, ensemble_k)  # fmt: skip
    was_training, own_precision = policy.training, policy.inference_precision
    switch = precision is not None and precision != own_precision  # else its bf16 setting stays as it is
    policy.eval()
    try:
        if switch:
            policy.set_inference_precision(precision)
        return setup.run(
            policy, Path(out), trials, seed, video, batch_size, image_size, str(policy.device),
            policy_info={"name": name},
        )  # fmt: skip
    finally:
        if switch:
            policy.set_inference_precision(own_precision)
        policy.train(was_training)


@dataclass(frozen=True)
class _SimSetup:
    """What an evaluation in cage.sim needs besides the policy, checked before it loads."""

    sim: Any
    task: str
    levels_file: str
    level_table: dict[str, Any]
    spec: Any
    config: RolloutConfig
    layouts: dict[str, Any] | None
    positions_file: str | None

    @classmethod
    def make(
        cls,
        task,
        levels,
        level_names,
        trials,
        positions,
        max_steps,
        inference_interval,
        ensemble_horizon,
        ensemble_k=ENSEMBLE_K,
    ) -> _SimSetup:
        sim = _import_sim()
        if task not in sim.TASKS:
            raise ValueError(f"unknown task {task!r}; cage.sim provides {list(sim.TASKS)}")
        level_table = select_levels(sim.load_levels(levels), level_names, source=str(levels))
        spec = sim.task_spec(task)
        layouts = None
        if positions is not None:
            layouts = load_positions(positions)
            check_positions(layouts, spec, trials, where=str(positions))
            layouts = {**layouts, "n": trials, "positions": layouts["positions"][:trials]}
        config = RolloutConfig(
            max_steps=spec.max_steps if max_steps is None else max_steps,
            inference_interval=inference_interval,
            ensemble_horizon=ensemble_horizon,
            ensemble_k=(ensemble_k,) * 3 if isinstance(ensemble_k, (int, float)) else tuple(ensemble_k),
        )
        positions_file = None if positions is None else str(positions)
        return cls(sim, task, str(levels), level_table, spec, config, layouts, positions_file)

    def run(
        self, policy, out, trials, seed, video, batch_size, image_size, device, policy_info
    ) -> dict[str, Any]:
        # Frames as training saw them: rendered at the recorded size, through the shards' JPEG codec.
        manifest = policy.data_manifest or {}
        size = image_size or recorded_image_size(manifest, policy.cameras) or policy.resize_size
        quality = manifest.get("jpeg_quality")

        def make_env(level: Any) -> Env:
            env = self.sim.TabletopEnv(task=self.task, level=level, image_size=size, seed=seed)
            return env if quality is None else RecordedFrames(env, quality)

        def expert_reference(level: Any, positions: Sequence[Mapping[str, Any]]) -> list[Trajectory]:
            # One env for the level's trials (each path starts with a reset); the expert acts on the
            # simulator's state, not on the images: the smallest frames do.
            env = self.sim.TabletopEnv(task=self.task, level=level, image_size=16, seed=seed)
            try:
                return [Trajectory(*self.sim.expert_path(env, position)) for position in positions]
            finally:
                env.close()

        return run_evaluation(
            policy, self.spec, self.level_table, make_env, out, trials=trials, seed=seed, config=self.config,
            video=video, batch_size=batch_size, positions=self.layouts,
            reference=expert_reference if hasattr(self.sim, "expert_path") else None,
            settings={
                "simulator_revision": SIMULATOR_REVISION,
                "levels_file": self.levels_file, "image_size": size, "jpeg_quality": quality,
                "device": device, "precision": getattr(policy, "inference_precision", "32-true"),
                "out": str(out), "positions_file": self.positions_file,
            },
            policy_info=policy_info,
        )  # fmt: skip


def run_evaluation(
    policy: Policy,
    spec: EvaluationSpec,
    levels: Mapping[str, Any],
    make_env: Callable[[Any], Env],
    out: str | Path,
    trials: int = 15,
    seed: int = 0,
    config: RolloutConfig | None = None,
    video: bool = True,
    batch_size: int | None = None,
    settings: Mapping[str, Any] | None = None,
    policy_info: Mapping[str, Any] | None = None,
    positions: Mapping[str, Any] | None = None,
    reference: Callable[[Any, Sequence[Mapping[str, Any]]], list[Trajectory]] | None = None,
) -> dict[str, Any]:
    """`evaluate` for a policy object and any environment factory (what `evaluate` wires to cage.sim).

    Args:
        policy: the policy, ready for inference.
        spec: the task: objects, regions and radii (positions), stages, ``max_steps``.
        levels: level name -> level, in run order; each is handed to ``make_env``.
        make_env: level -> a fresh environment, one per trial of a batch; each is closed
            (``env.close()``, when it has one) after its batch.
        out: output folder.
        trials: episodes per level.
        seed: seeds the positions and the sampling noise (once per batch of trials).
        config: rollout settings (default: the official ones and the task's ``max_steps``).
        video: keep a video of the first trial per level.
        batch_size: trials per lockstep batch (default: all of a level's trials).
        settings: extra entries for the results' ``settings`` (e.g. the levels file).
        policy_info: extra entries for the results' ``policy`` (e.g. its folder).
        positions: a positions document of at least ``trials`` layouts (default: seeded ones,
            `positions_document`).
        reference: (level, the trials' positions) -> what a reference (the task's scripted expert) does
            from each, drawn under the level's trials in ``trajectories.png``; None draws none.

    Returns:
        The ``results.json`` document.
    """
    if trials < 1:
        raise ValueError(f"need trials >= 1, got {trials=}")
    batch_size = trials if batch_size is None else batch_size
    if batch_size < 1:
        raise ValueError(f"need batch_size >= 1, got {batch_size=}")
    if not levels:
        raise ValueError("no levels to evaluate")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} exists and is not a folder")
    config = config or RolloutConfig(max_steps=spec.max_steps)
    positions = positions_document(spec, trials, seed) if positions is None else positions
    if len(positions["positions"]) < trials:
        raise ValueError(f"positions hold {len(positions['positions'])} layouts, {trials} trials asked")
    postprocess = PostProcess.for_policy(policy)
    records: dict[str, list[TrialRecord]] = {}
    videos: dict[str, tuple[bytes, str]] = {}

    start = time.perf_counter()
    total = len(levels) * trials
    with progress_bar(total=total, desc=f"evaluate {spec.name}", bar_format=PROGRESS_FORMAT) as bar:

        def advance(trials_done: float) -> None:
            # Shares of 1 / max_steps add up to a whole trial only up to rounding: never past the total.
            bar.update(min(trials_done, bar.total - bar.n))

        for name, level in levels.items():
            records[name] = []
            for first in range(0, trials, batch_size):
                batch = range(first, min(first + batch_size, trials))
                envs = _make_envs(make_env, level, len(batch))
                try:
                    batch_records, batch_frames = rollout_batch(
                        policy, envs, config, [positions["positions"][i] for i in batch], list(batch),
                        batch_seed(seed, first), postprocess, [video and i == 0 for i in batch], advance,
                    )  # fmt: skip
                finally:
                    _close(envs)
                records[name].extend(batch_records)
                for record, frames in zip(batch_records, batch_frames, strict=True):
                    if frames:
                        videos[name] = level_video(frames, name, record, config.video_stride)
                bar.set_postfix(level=name, success=sum(r.success for r in records[name]))
    wall_s = time.perf_counter() - start
    references = None
    if reference is not None:  # after the timing: the reference is not the policy's evaluation
        references = {}
        with progress_bar(total=total, desc="expert paths for trajectories.png", unit="trial") as bar:
            for name, level in levels.items():
                references[name] = reference(level, positions["positions"][:trials])
                bar.update(trials)

    settings = {"batch_size": batch_size, **(settings or {}), "software": software_versions()}
    results = build_results(
        spec, records, config, policy, seed, wall_s,
        levels=levels, settings=settings,
        policy_info=policy_info, postprocess=postprocess,
    )  # fmt: skip
    trajectories = {name: [r.trajectory for r in level_records] for name, level_records in records.items()}
    write_report(out, results, positions, videos, trajectories, references)
    return results


def _make_envs(make_env: Callable[[Any], Env], level: Any, n: int) -> list[Env]:
    """``n`` fresh environments of a level; those already built are closed if one fails."""
    envs: list[Env] = []
    try:
        for _ in range(n):
            envs.append(make_env(level))
    except BaseException:
        _close(envs)
        raise
    return envs


def _close(envs: Sequence[Env]) -> None:
    for env in envs:
        if hasattr(env, "close"):  # the contract's renderer must be freed; a stand-in may have none
            env.close()


def select_levels(table: Mapping[str, Any], names: Sequence[str] | str | None, source: str) -> dict[str, Any]:
    """The levels to run, in file order when ``names`` is None, else in the given order (one name or several).

    Raises:
        ValueError: a name that the levels file does not define.
    """
    if names is None:
        return dict(table)
    if isinstance(names, str):  # `--level_names L0` on the command line; not its characters
        names = [names]
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(f"unknown level(s) {unknown} in levels {source!r}; it defines {list(table)}")
    return {n: table[n] for n in names}


def batch_seed(seed: int, first_trial: int) -> int:
    """The sampling seed of the batch of trials that starts at ``first_trial``, the same at every level."""
    return int(np.random.SeedSequence((seed, first_trial)).generate_state(1)[0])


def _import_sim():
    """``cage.sim``, checked for the API of docs/sim-contract.md."""
    try:
        import cage.sim as sim
    except ImportError as error:
        raise ImportError(
            f"the closed-loop evaluation needs the simulator (cage.sim): {error}. "
            "Install its extras with `pip install -e '.[sim]'`."
        ) from error
    missing = [name for name in SIM_API if not hasattr(sim, name)]
    if missing:
        raise ImportError(f"cage.sim lacks {missing} of its contract (docs/sim-contract.md)")
    return sim
