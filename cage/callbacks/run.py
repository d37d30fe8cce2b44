"""What a fit leaves behind: its run folder, throughput, its config on the MLflow run, the exported policy."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback, ModelCheckpoint, WeightAveraging
from lightning.pytorch.cli import SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_info

from cage import tracking
from cage.constants import ACTION, CONFIG_FILENAME
from cage.utils import software_versions

RECORDED_KEYS = ("seed_everything", "trainer", "data", "model", "ckpt_path")


def run_directory(trainer: pl.Trainer) -> Path:
    """Local folder of this run: ``<default_root_dir>/<experiment id>/<run id>`` under MLflow.

    The same folder Lightning's ModelCheckpoint picks when the logger has no local save_dir.
    """
    logger = trainer.logger
    if isinstance(logger, MLFlowLogger):
        return Path(trainer.default_root_dir) / str(logger.experiment_id) / str(logger.run_id)
    return Path(trainer.log_dir or trainer.default_root_dir)


class SamplesPerSecond(Callback):
    """Logs ``train/samples_per_sec`` (all ranks together), averaged over each logging interval."""

    def __init__(self) -> None:
        self._start: float | None = None
        self._samples = 0

    def on_train_batch_start(self, trainer: pl.Trainer, *args: Any) -> None:
        if self._start is None:
            self._start = time.perf_counter()

    def on_train_batch_end(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs, batch, batch_idx
    ) -> None:
        self._samples += batch[ACTION].shape[0]
        if trainer.global_step % max(trainer.log_every_n_steps, 1):
            return
        elapsed = time.perf_counter() - self._start
        rate = self._samples * trainer.world_size / max(elapsed, 1e-9)
        pl_module.log("train/samples_per_sec", rate, batch_size=1, rank_zero_only=True)
        self._start, self._samples = time.perf_counter(), 0

    def on_train_epoch_end(self, *args: Any) -> None:
        self._start = None  # validation time is not training throughput
        self._samples = 0


class TrackedConfig(SaveConfigCallback):
    """Writes the resolved config into the run folder and records it on the MLflow run.

    On the run: every config value as a parameter (``model/init_args/lr``), the YAML as an artifact, and
    tags for the policy, the config files and preset, the experiment, the git commit and the data
    manifest's hash. Replaces LightningCLI's default, which asserts on a non-file MLflow tracking URI
    (Lightning issue #19441).
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs["save_to_log_dir"] = False
        super().__init__(*args, **kwargs)

    def save_config(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if trainer.fast_dev_run:
            return
        path = run_directory(trainer) / CONFIG_FILENAME
        path.parent.mkdir(parents=True, exist_ok=True)
        self.parser.save(self.config, str(path), skip_none=False, overwrite=True, multifile=False)
        logger = trainer.logger
        if not isinstance(logger, MLFlowLogger):
            return
        client, run_id = logger.experiment, logger.run_id
        config = self.config.clone().as_dict()
        config_files = [str(f) for f in config.pop("config", None) or []]
        recorded = {k: config[k] for k in RECORDED_KEYS if k in config}
        tracking.log_params(client, run_id, tracking.flatten_params(recorded))
        client.log_artifact(run_id, str(path))
        existing = client.get_run(run_id).data.tags
        tags = {
            f"{tracking.TAG}policy": type(pl_module).__name__,
            f"{tracking.TAG}configs": ",".join(tracking.display_path(f) for f in config_files),
            **tracking.git_tags(),
            **{f"{tracking.TAG}software.{name}": v for name, v in software_versions().items()},
        }
        if (preset := tracking.preset_name(config_files)) and f"{tracking.TAG}preset" not in existing:
            tags[f"{tracking.TAG}preset"] = preset
        if f"{tracking.TAG}experiment" not in existing:
            tags[f"{tracking.TAG}experiment"] = client.get_experiment(logger.experiment_id).name
        manifest = getattr(trainer.datamodule, "manifest", None)
        if manifest is not None:
            tags[f"{tracking.TAG}data_manifest_sha256"] = tracking.manifest_sha256(manifest)
        if shards := (config.get("data") or {}).get("shards"):
            tags[f"{tracking.TAG}data_shards"] = str(shards)
        for key, value in tags.items():
            client.set_tag(run_id, key, value)


class ExportPolicy(Callback):
    """At the end of fit, exports the (EMA) policy to ``<run folder>/policy``; under MLflow, logs the
    folder as an artifact and registers it in the Model Registry.

    The registered model is named after the run's ``cage.experiment`` tag (``transport/cage`` ->
    ``transport.cage``; a study member's with its preset, ``transport.cage.paper``); each version gets
    the alias ``last``, and ``best`` while its final value of the run's selection metric is the best: the
    monitor of the run's first ModelCheckpoint that has one (so a run that keeps checkpoints by
    closed-loop success, `ClosedLoopSuccess`, also registers by it), else ``val/loss`` (MLflow reserves
    ``latest``: ``models:/<name>/latest`` is the newest version).

    Args:
        dirname: name of the export folder inside the run folder.
        register: register the exported policy in the Model Registry.
    """

    def __init__(self, dirname: str = "policy", register: bool = True) -> None:
        self.dirname = dirname
        self.register = register
        self.export_dir: Path | None = None

    def on_save_checkpoint(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict
    ) -> None:
        # So that `cage export` of any checkpoint records its evaluations on this run.
        if (reference := _run_reference(trainer)) is not None:
            checkpoint[tracking.CHECKPOINT_RUN_KEY] = asdict(reference)

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.fast_dev_run or not trainer.is_global_zero:
            return
        run_dir = run_directory(trainer)
        config = run_dir / CONFIG_FILENAME
        averaged = any(isinstance(c, WeightAveraging) for c in trainer.callbacks)
        weights = "average" if averaged else "current"
        state = tracking.training_state_text(trainer.global_step, trainer.current_epoch, weights, None)
        extra = {tracking.TRAINING_STATE: state}
        if config.is_file():
            extra[CONFIG_FILENAME] = config.read_text()
        logger = trainer.logger
        reference = _run_reference(trainer)
        if reference is not None:
            extra[tracking.RUN_REFERENCE] = tracking.run_reference_text(reference)
        self.export_dir = pl_module.save_pretrained(run_dir / self.dirname, extra_files=extra)
        rank_zero_info(f"Exported policy: {self.export_dir}")
        if reference is None:
            return
        client = logger.experiment
        artifact_path = unused_artifact_path(client, reference.run_id, self.dirname, trainer.global_step)
        client.log_artifacts(reference.run_id, str(self.export_dir), artifact_path=artifact_path)
        if self.register:
            tags = client.get_run(reference.run_id).data.tags
            name = tracking.registered_model_name(
                tags.get(f"{tracking.TAG}experiment") or client.get_experiment(logger.experiment_id).name,
                tags.get(f"{tracking.TAG}preset"),
            )
            monitor, mode = selection_metric(trainer)
            score = trainer.callback_metrics.get(monitor)
            version = tracking.register_policy(
                reference, name, artifact_path, None if score is None else float(score), monitor, mode
            )
            rank_zero_info(f"Registered model {name} version {version} (models:/{name}/{version})")
        rank_zero_info(
            f"MLflow run {reference.run_id} (experiment {reference.experiment_id}) "
            f"at {reference.tracking_uri}"
        )


def unused_artifact_path(client: Any, run_id: str, dirname: str, step: int) -> str:
    """``dirname``, or ``<dirname>-step<step>`` where the run has it already (a fit resumed into its own
    run): a registered version's source is not copied, and logging over it would change its weights."""
    taken = {item.path for item in client.list_artifacts(run_id)}
    if dirname not in taken:
        return dirname
    path, n = f"{dirname}-step{step}", 1
    while path in taken:  # the same step exported again
        n += 1
        path = f"{dirname}-step{step}-{n}"
    return path


def selection_metric(trainer: pl.Trainer) -> tuple[str, str]:
    """(monitor, mode) of the run's first ModelCheckpoint that has a monitor; ("val/loss", "min") if none."""
    for callback in trainer.checkpoint_callbacks:
        if isinstance(callback, ModelCheckpoint) and callback.monitor:
            return callback.monitor, callback.mode
    return "val/loss", "min"


def _run_reference(trainer: pl.Trainer) -> tracking.RunReference | None:
    """The MLflow run of a fit; None when it is not tracked."""
    logger = trainer.logger
    if not isinstance(logger, MLFlowLogger):
        return None
    return tracking.RunReference(logger._tracking_uri, logger.run_id, str(logger.experiment_id))
