"""`cage study run`: train and evaluate every member of a study as nested MLflow runs under one parent.

Re-running resumes: a member whose last run finished (trained, evaluated, logged) with the same
fingerprint is skipped; a member whose configs or protocol changed since is an error unless ``force``,
and its finished run is marked superseded once the new one has finished (until then the report keeps it);
an interrupted member is trained again (a run of it left RUNNING ends KILLED).

``seeds`` trains each member once per seed, replicates the report averages; seeds added to a finished
study train only the new ones (a run made before studies had seeds counts as its configs' seed). A member
changed since any of its seeds ran is an error at every seed, and once forced runs have finished, its
runs of the seeds not asked for are superseded too: the rest would not be replicates of the new ones.

``members`` runs a share of a study, so that its members can train side by side (one per GPU or node,
`launch/study.sbatch`) against one tracking server: every process files its members under the same
parent run (processes that start together converge on the first parent created) and waits for whichever
of them generates a task's demonstrations; each writes the report of what has finished when it ends,
and the parent run ends with the last of them.
"""

from __future__ import annotations

import fcntl
import json
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from cage import tracking
from cage.constants import SIMULATOR_REVISION
from cage.study.registry import (
    EXPERIMENTS_FILE,
    STUDIES_FILE,
    Member,
    Preset,
    Registry,
    Study,
    load_registry,
)
from cage.study.runs import (
    DONE,
    EVALUATING,
    FAILED,
    FINGERPRINT,
    LEVELS,
    MEMBER,
    MEMBERS,
    PRESET,
    PRESET_DESCRIPTION,
    ROLE,
    SEED,
    STAGES,
    STATUS,
    STUDY,
    SUPERSEDED,
    TRAINING,
    create_parent,
    end_interrupted_runs,
    end_share,
    experiment_name,
    find_parent,
    member_runs,
    replicate,
)
from cage.utils import safe_file_name

# A member trains in this process on one device, whatever its configs say: Lightning's DDP would start
# every other rank by running this process's command line again, the whole `cage study run`. Members
# scale out side by side instead (``members``, launch/study.sbatch); one experiment on several GPUs is a
# `cage fit` (launch/torchrun.sh).
ONE_DEVICE = ("--trainer.devices=1", "--trainer.num_nodes=1")


class StudyError(RuntimeError):
    """A study cannot run as asked (a member changed since it ran, data that contradicts the preset)."""


@dataclass
class MemberOutcome:
    name: str
    run_id: str
    trained: bool  # False: skipped, finished earlier with the same fingerprint
    seed: int | None = None


def run_study(
    name: str,
    preset: str = "cpu",
    registry: str | Path | None = None,
    force: bool = False,
    out: str | Path = "outputs/studies",
    data_root: str | Path = "data",
    tracking_uri: str | None = None,
    members: list[str] | None = None,
    seeds: list[int] | None = None,
) -> list[MemberOutcome]:
    """Train and evaluate every member of study ``name`` at ``preset``, then attach its report.

    Args:
        name: a study of ``registry/studies.yaml``.
        preset: a preset of ``registry/presets.yaml`` (smoke, cpu, paper).
        registry: the registry folder (default: ``./registry``).
        force: retrain members whose configs changed since they ran, instead of stopping.
        out: training runs and evaluation reports go to ``<out>/<study>/<preset>/<member>``.
        data_root: demonstrations are generated once per task into ``<data_root>/<preset>/<task>``.
        tracking_uri: MLflow store (default: ``MLFLOW_TRACKING_URI``, else ``sqlite:///mlflow.db``).
        members: only these of the study's members (default: all), to train members side by side in
            several processes against one tracking server; run each member in one process at a time.
        seeds: train each member once per seed (``seed_everything``), replicates that the report averages
            (mean and standard deviation); default: once, with its configs' seed. Seeds added to a
            finished study train only the new ones.
    """
    from mlflow import MlflowClient

    reg = load_registry(registry)
    study, chosen = reg.study(name), reg.preset(preset)
    selected = [reg.member(e, chosen, study.levels) for e in _selected(study, members)]
    check_evaluation_protocol(reg, study, selected)
    if seeds is not None and (
        not seeds or len(set(seeds)) != len(seeds) or not all(type(s) is int for s in seeds)
    ):
        raise StudyError(f"study {name!r}: seeds must be distinct integers, got {seeds}")
    jobs = [(m, seed) for m in selected for seed in (seeds if seeds is not None else [m.seed])]
    uri = tracking_uri or tracking.default_tracking_uri()
    tracking.check_tracking_uri(uri)
    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name(experiment_name(name))
    experiment_id = (
        experiment.experiment_id if experiment else client.create_experiment(experiment_name(name))
    )

    parent = find_parent(client, experiment_id, name, preset)
    existing = member_runs(client, experiment_id, parent.info.run_id, finished=True) if parent else {}
    finished = {(m.experiment.name, seed): replicate(existing, m, seed) for m, seed in jobs}
    # Any of a member's seeds, not only those asked for: a new seed of a changed member would not be a
    # replicate of the others.
    stale = {
        m.experiment.name: [
            run for (member, _), run in existing.items()
            if member == m.experiment.name and run.data.tags.get(FINGERPRINT) != m.fingerprint
        ]
        for m in selected
    }  # fmt: skip
    changed = [
        f"{m.experiment.name} (fingerprint {stale[m.experiment.name][0].data.tags.get(FINGERPRINT)}, "
        f"now {m.fingerprint})"
        for m in selected
        if stale[m.experiment.name]
    ]
    if changed and not force:
        raise StudyError(
            f"study {name!r} ({preset}): member(s) changed since they ran: {'; '.join(changed)}. "
            "A fingerprint covers what a member's configs set, the preset's protocol, the task's scripted "
            f"expert and the simulator's revision (now {SIMULATOR_REVISION}). "
            "Pass --force to retrain them (their old runs are kept, marked superseded)."
        )
    if parent is None:
        parent = create_parent(client, experiment_id, study, preset)
    parent_id = parent.info.run_id
    client.update_run(parent_id, status="RUNNING")
    # Tags, not params: a study may gain members or levels between two runs (params are immutable).
    for key, values in ((MEMBERS, study.experiments), (LEVELS, study.levels), (STAGES, study.stages or ())):
        client.set_tag(parent_id, key, ",".join(values))
    client.set_tag(parent_id, PRESET_DESCRIPTION, chosen.description)

    outcomes = []
    try:
        for number, (member, seed) in enumerate(jobs, 1):
            previous = finished[(member.experiment.name, seed)]
            what = member.experiment.name + (f" (seed {seed})" if seeds is not None else "")
            progress = f"[{name} {number}/{len(jobs)}] {what}"  # where a study of hours stands
            if previous is not None and previous.data.tags.get(FINGERPRINT) == member.fingerprint:
                print(f"{progress}: finished earlier (run {previous.info.run_id}), skipped")
                if seed is not None and SEED not in previous.data.tags:  # made before studies had seeds
                    client.set_tag(previous.info.run_id, SEED, str(seed))
                outcomes.append(
                    MemberOutcome(member.experiment.name, previous.info.run_id, trained=False, seed=seed)
                )
                continue
            end_interrupted_runs(client, experiment_id, parent_id, member, seed)
            run_id = _run_member(
                client, uri, experiment_id, parent_id, study, chosen, member, Path(out), Path(data_root),
                seed, replicate=seeds is not None, progress=progress,
            )  # fmt: skip
            if previous is not None:  # only now: until the new run is done, the report keeps the old one
                client.set_tag(previous.info.run_id, STATUS, SUPERSEDED)
            outcomes.append(MemberOutcome(member.experiment.name, run_id, trained=True, seed=seed))
        for runs in stale.values():  # forced: the seeds not retrained are no replicates of the new runs
            for run in runs:
                client.set_tag(run.info.run_id, STATUS, SUPERSEDED)
        from cage.study.report import report_study

        report_study(name, preset, out=out, tracking_uri=uri)
    except BaseException:
        end_share(client, experiment_id, parent_id, study, failed=True)
        raise
    end_share(client, experiment_id, parent_id, study, failed=False)
    return outcomes


def check_evaluation_protocol(reg: Registry, study: Study, members: list[Member]) -> None:
    """The levels and stages a study shows exist for each of ``members``: a typo fails before anything
    trains, not at the first member's evaluation."""
    from cage.sim import load_levels, task_spec

    where = f"{reg.root / STUDIES_FILE}: study {study.name!r}"
    for member in members:
        exp = member.experiment
        try:
            defined = load_levels(exp.levels)
        except ValueError as exc:
            raise StudyError(f"{reg.root / EXPERIMENTS_FILE}: experiment {exp.name!r}: {exc}") from None
        missing = [level for level in study.levels if level not in defined]
        if missing:
            raise StudyError(
                f"{where}, field 'levels': {missing} not in the levels {exp.levels!r} of experiment "
                f"{exp.name!r}; they define {list(defined)}"
            )
        stages = task_spec(exp.task).stages
        unknown = [stage for stage in study.stages or () if stage not in stages]
        if unknown:
            raise StudyError(
                f"{where}, field 'stages': {unknown} are not stages of task {exp.task!r} (experiment "
                f"{exp.name!r}); its stages are {list(stages)}"
            )


def _selected(study: Study, members: list[str] | None) -> tuple[str, ...]:
    """The study's experiments that ``members`` names, in the study's order (all for None)."""
    if members is None:
        return study.experiments
    unknown = [m for m in members if m not in study.experiments]
    if unknown or not members:
        raise StudyError(
            f"study {study.name!r}: members must name some of its members, got {members}; "
            f"its members: {', '.join(study.experiments)}"
        )
    return tuple(e for e in study.experiments if e in members)


def _run_member(
    client, uri: str, experiment_id: str, parent_id: str, study: Study, preset: Preset, member: Member,
    out: Path, data_root: Path, seed: int | None, replicate: bool, progress: str,
) -> str:  # fmt: skip
    """Train and evaluate ``member`` with ``seed`` (``replicate``: one of the study's seeds, in a folder and
    run name of its own); returns the run's id. ``progress`` starts each line it prints."""
    from cage.callbacks import ExportPolicy
    from cage.evaluation import evaluate
    from cage.training import CageCLI

    exp = member.experiment
    shards = ensure_data(exp.task, preset, data_root)
    tags = {
        "mlflow.parentRunId": parent_id, ROLE: "member", STUDY: study.name, PRESET: preset.name,
        MEMBER: exp.name, f"{tracking.TAG}experiment": exp.name, FINGERPRINT: member.fingerprint,
        STATUS: TRAINING, f"{tracking.TAG}task": exp.task, f"{tracking.TAG}label": exp.label,
    }  # fmt: skip
    if seed is not None:
        tags[SEED] = str(seed)
    what = exp.name + (f" (seed {seed})" if replicate else "")
    run_id = client.create_run(experiment_id, run_name=what, tags=tags).info.run_id
    folder = out / study.name / preset.name / safe_file_name(exp.name)
    if replicate:
        folder = folder / f"seed-{seed}"
    print(f"{progress}: training (run {run_id})")
    logger = {
        "class_path": "lightning.pytorch.loggers.MLFlowLogger",
        "init_args": {
            "tracking_uri": uri, "run_id": run_id, "experiment_name": experiment_name(study.name),
            "log_model": True,
        },
    }  # fmt: skip
    args = [
        "fit", *(f"--config={p}" for p in member.configs), f"--data.shards={shards}",
        f"--trainer.default_root_dir={folder / 'runs'}", f"--trainer.logger={json.dumps(logger)}",
        *member.args, *([f"--seed_everything={seed}"] if seed is not None else []), *ONE_DEVICE,
    ]  # fmt: skip
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
            cli = CageCLI(args=args)
        export = next(c for c in cli.trainer.callbacks if isinstance(c, ExportPolicy)).export_dir
        if export is None:
            raise StudyError(f"{exp.name}: training ended without an exported policy")
        # Lightning's logger ended the run FINISHED as the fit ended: until it is evaluated it is not.
        client.update_run(run_id, status="RUNNING")
        client.set_tag(run_id, STATUS, EVALUATING)
        print(f"{progress}: evaluating at {', '.join(study.levels)} ({member.trials} trials each)")
        results = evaluate(
            export, exp.task, levels=exp.levels, trials=member.trials, out=folder / "evaluation",
            level_names=list(study.levels), max_steps=member.max_steps, video=member.video,
            inference_interval=member.inference_interval,
            overwrite=True,  # a member run again (its last run failed) replaces its own report
            **member.ensemble,
        )  # fmt: skip
        tracking.log_evaluation(
            tracking.RunReference(uri, run_id),
            results,
            folder / "evaluation",
            tracking.read_training_state(export),
        )
        client.set_tag(run_id, STAGES, ",".join(results["stages"]))
    except BaseException:
        client.set_tag(run_id, STATUS, FAILED)
        client.set_terminated(run_id, status="FAILED")
        raise
    client.set_tag(run_id, STATUS, DONE)
    client.set_terminated(run_id, status="FINISHED")
    return run_id


def ensure_data(task: str, preset: Preset, data_root: Path) -> Path:
    """``<data_root>/<preset>/<task>``: generated on first use, checked against the preset afterwards.
    One process generates it; the others (members trained side by side) wait for it."""
    from cage.data.manifest import MANIFEST_NAME, load_manifest

    folder = data_root / preset.name / task
    manifest_path = folder / MANIFEST_NAME
    with _exclusive(data_root / preset.name / f".{task}.lock", f"{task} demonstrations in {folder}"):
        if not manifest_path.is_file():
            from cage.data.sources.sim import generate

            workers = max(1, min(os.cpu_count() or 1, 2, preset.episodes // 4))
            print(
                f"generating {preset.episodes} {task} demonstrations at {preset.image_size} px into {folder}"
            )
            generate(task, preset.episodes, str(folder), workers=workers, image_size=preset.image_size)
            return folder
    from cage.data.sources.sim import outdated

    manifest = load_manifest(manifest_path)
    size = manifest["cameras"]["fixed"]["height"]
    if manifest["num_episodes"] != preset.episodes or size != preset.image_size:
        raise StudyError(
            f"{manifest_path}: {manifest['num_episodes']} episodes at {size} px, "
            f"but preset {preset.name!r} asks "
            f"for {preset.episodes} at {preset.image_size} px; remove {folder} to regenerate it"
        )
    reason = outdated(manifest.get("source"), task)
    if reason is not None:
        raise StudyError(f"{manifest_path}: {reason}; remove {folder} to regenerate it")
    return folder


@contextmanager
def _exclusive(lock: Path, what: str) -> Iterator[None]:
    """Hold an exclusive lock on the file ``lock`` (created if missing; released when the process ends)."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"waiting for another process to write the {what}")
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def study_members(name: str, registry: str | Path | None = None) -> str:
    """The members of study ``name``, one per line (for scripts: `launch/study.sbatch`)."""
    return "\n".join(load_registry(registry).study(name).experiments)


def list_studies(registry: str | Path | None = None) -> str:
    """The studies, their members and levels, and the presets (for ``cage study list``)."""
    reg: Registry = load_registry(registry)
    lines = []
    for study in reg.studies.values():
        lines.append(f"{study.name}: {study.description}")
        lines.append(f"  levels: {', '.join(study.levels)}")
        for name in study.experiments:
            exp = reg.experiments[name]
            stack = " + ".join(os.path.relpath(p, reg.root.parent) for p in exp.configs)
            lines.append(f"  - {name:<32} {exp.label:<26} {stack}")
    lines.append("presets: " + "; ".join(f"{p.name} ({p.description})" for p in reg.presets.values()))
    return "\n".join(lines)
