"""Training callbacks: EMA with Diffusion Policy's warm-up, throughput, config tracking, policy export."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, WeightAveraging
from lightning.pytorch.cli import SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_info

from cage import tracking
from cage.constants import ACTION, CONFIG_FILENAME

RECORDED_KEYS = ("seed_everything", "trainer", "data", "model", "ckpt_path")


class DiffusionEMA(WeightAveraging):
    """EMA of the weights with Diffusion Policy's warm-up, used for validation and export.

    decay = 1 - (1 + step / inv_gamma) ** -power, clamped to [min_decay, max_decay]: the average
    follows the weights closely early on and slows down as training settles (DP's ``EMAModel``;
    Lightning's ``EMAWeightAveraging`` uses a fixed decay). The official CAGE code has no EMA.

    The update is one foreach ``lerp_`` per device and dtype group (a Python loop over ~300 tensors
    cost 58 ms a step on 2 CPU cores, against 7 ms). Note: ``AveragedModel`` copies the whole module,
    frozen DINOv2 base included (memory cost of one more copy of the backbone).

    Args:
        power: warm-up exponent (DP: 0.75).
        inv_gamma: warm-up time scale in steps (DP: 1.0).
        min_decay: lower clamp of the decay.
        max_decay: upper clamp of the decay (DP: 0.9999).
        device: where to keep the average (None: the model's device).
    """

    def __init__(
        self,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        min_decay: float = 0.0,
        max_decay: float = 0.9999,
        device: str | None = None,
    ) -> None:
        if not 0.0 <= min_decay <= max_decay < 1.0:
            raise ValueError(f"need 0 <= min_decay <= max_decay < 1, got {min_decay=} {max_decay=}")
        self.power, self.inv_gamma = power, inv_gamma
        self.min_decay, self.max_decay = min_decay, max_decay
        super().__init__(device=device, use_buffers=True, multi_avg_fn=self._ema)

    def decay(self, step: int | torch.Tensor) -> torch.Tensor:
        """Decay applied at the update after ``step`` earlier averaged updates (DP's step counting)."""
        step = torch.as_tensor(step, dtype=torch.float64) - 1
        value = 1.0 - (1.0 + step.clamp(min=0) / self.inv_gamma) ** -self.power
        return torch.where(step <= 0, torch.zeros_like(value), value).clamp(self.min_decay, self.max_decay)

    def _ema(
        self, averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged: torch.Tensor
    ) -> None:
        """averaged <- decay * averaged + (1 - decay) * current, in place, for one dtype's tensors."""
        if not averaged[0].is_floating_point():  # integer buffers (counters) follow the model
            torch._foreach_copy_(averaged, current)
            return
        torch._foreach_lerp_(averaged, current, 1.0 - float(self.decay(num_averaged)))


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
    ``transport.cage``); each version gets the alias ``last``, and ``best`` while its final validation
    loss is the lowest (MLflow reserves ``latest``: ``models:/<name>/latest`` is the newest version).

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
        client.log_artifacts(reference.run_id, str(self.export_dir), artifact_path=self.dirname)
        if self.register:
            experiment = client.get_run(reference.run_id).data.tags.get(f"{tracking.TAG}experiment")
            name = tracking.registered_model_name(
                experiment or client.get_experiment(logger.experiment_id).name
            )
            val_loss = trainer.callback_metrics.get("val/loss")
            version = tracking.register_policy(
                reference, name, self.dirname, None if val_loss is None else float(val_loss)
            )
            rank_zero_info(f"Registered model {name} version {version} (models:/{name}/{version})")
        rank_zero_info(
            f"MLflow run {reference.run_id} (experiment {reference.experiment_id}) "
            f"at {reference.tracking_uri}"
        )


def _run_reference(trainer: pl.Trainer) -> tracking.RunReference | None:
    """The MLflow run of a fit; None when it is not tracked."""
    logger = trainer.logger
    if not isinstance(logger, MLFlowLogger):
        return None
    return tracking.RunReference(logger._tracking_uri, logger.run_id, str(logger.experiment_id))
