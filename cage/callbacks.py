"""Training callbacks: EMA with Diffusion Policy's warm-up, throughput, config tracking, policy export, and
closed-loop success in the simulator as a metric to select checkpoints by."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, get_args

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint, WeightAveraging
from lightning.pytorch.cli import SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_info
from torch import nn

from cage import tracking
from cage.constants import ACTION, CONFIG_FILENAME, ENSEMBLE_HORIZON, InferencePrecision
from cage.utils import software_versions

RECORDED_KEYS = ("seed_everything", "trainer", "data", "model", "ckpt_path")


class DiffusionEMA(WeightAveraging):
    """EMA of the weights with Diffusion Policy's warm-up, used for validation and export.

    decay = 1 - (1 + step / inv_gamma) ** -power, clamped to [min_decay, max_decay]: the average
    follows the weights closely early on and slows down as training settles (DP's ``EMAModel``;
    Lightning's ``EMAWeightAveraging`` uses a fixed decay). The official CAGE code has no EMA.

    The update is one foreach ``lerp_`` per device and dtype group (a Python loop over ~300 tensors
    cost 58 ms a step on 2 CPU cores, against 7 ms). Only what trains is averaged: the average shares
    the module's frozen parameters (CAGE's DINOv2-L base, 304 M) instead of copying them, and the update
    skips them. Nothing may change them in place (e.g. merge LoRA into the average: export a folder).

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
        self._training_weights: dict[str, torch.Tensor] | None = None  # set at the end of training

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if stage != "fit" or (self._device is not None and torch.device(self._device) != pl_module.device):
            super().setup(trainer, pl_module, stage)  # an average on another device holds its own copy
            return
        frozen = [
            (module_name, module, name, parameter)
            for module_name, module in pl_module.named_modules()
            for name, parameter in module.named_parameters(recurse=False)
            if not parameter.requires_grad
        ]
        for _, module, name, _ in frozen:  # left out of AveragedModel's deepcopy ...
            module._parameters[name] = None
        try:
            super().setup(trainer, pl_module, stage)
        finally:
            copies = dict(self._average_model.module.named_modules()) if self._average_model else {}
            for module_name, module, name, parameter in frozen:  # ... and then held by both
                module._parameters[name] = parameter
                if module_name in copies:
                    copies[module_name]._parameters[name] = parameter

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._training_weights = None
        # The average was copied before the policy's setup gave it its data's manifest (frame sizes).
        if self.averaged_module is not None and hasattr(pl_module, "data_manifest"):
            self.averaged_module.data_manifest = pl_module.data_manifest

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # The average now replaces the module's weights (for export), but a checkpoint is still written
        # after this: Lightning runs ModelCheckpoint last, and it saves last.ckpt at the end when training
        # stopped between two of its saves (max_time). Its current_model_state, what a resumed fit goes on
        # from, must be the weights that trained: kept here (the frozen ones the average shares are as
        # they were).
        state = pl_module.state_dict(keep_vars=True)
        frozen = {
            name
            for name, tensor in state.items()
            if isinstance(tensor, nn.Parameter) and not tensor.requires_grad
        }
        self._training_weights = {
            name: tensor if name in frozen else tensor.detach().clone() for name, tensor in state.items()
        }
        super().on_train_end(trainer, pl_module)

    def on_save_checkpoint(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        super().on_save_checkpoint(trainer, pl_module, checkpoint)
        if self._training_weights is not None and "current_model_state" in checkpoint:
            checkpoint["current_model_state"] = {k: v.detach() for k, v in self._training_weights.items()}

    def decay(self, step: int | torch.Tensor) -> torch.Tensor:
        """Decay applied at the update after ``step`` earlier averaged updates (DP's step counting)."""
        step = torch.as_tensor(step, dtype=torch.float64) - 1
        value = 1.0 - (1.0 + step.clamp(min=0) / self.inv_gamma) ** -self.power
        return torch.where(step <= 0, torch.zeros_like(value), value).clamp(self.min_decay, self.max_decay)

    @property
    def averaged_module(self) -> pl.LightningModule | None:
        """The averaged copy of the policy (None before the fit has set it up)."""
        return None if self._average_model is None else self._average_model.module

    def _ema(
        self, averaged: list[torch.Tensor], current: list[torch.Tensor], num_averaged: torch.Tensor
    ) -> None:
        """averaged <- decay * averaged + (1 - decay) * current, in place, for one dtype's tensors."""
        if not averaged[0].is_floating_point():  # integer buffers (counters) follow the model
            torch._foreach_copy_(averaged, current)
            return
        pairs = [(a, c) for a, c in zip(averaged, current, strict=True) if a.data_ptr() != c.data_ptr()]
        if pairs:  # shared (frozen) parameters are their own average
            averaged, current = (list(group) for group in zip(*pairs, strict=True))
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
        client.log_artifacts(reference.run_id, str(self.export_dir), artifact_path=self.dirname)
        if self.register:
            tags = client.get_run(reference.run_id).data.tags
            name = tracking.registered_model_name(
                tags.get(f"{tracking.TAG}experiment") or client.get_experiment(logger.experiment_id).name,
                tags.get(f"{tracking.TAG}preset"),
            )
            monitor, mode = selection_metric(trainer)
            score = trainer.callback_metrics.get(monitor)
            version = tracking.register_policy(
                reference, name, self.dirname, None if score is None else float(score), monitor, mode
            )
            rank_zero_info(f"Registered model {name} version {version} (models:/{name}/{version})")
        rank_zero_info(
            f"MLflow run {reference.run_id} (experiment {reference.experiment_id}) "
            f"at {reference.tracking_uri}"
        )


def selection_metric(trainer: pl.Trainer) -> tuple[str, str]:
    """(monitor, mode) of the run's first ModelCheckpoint that has a monitor; ("val/loss", "min") if none."""
    for callback in trainer.checkpoint_callbacks:
        if isinstance(callback, ModelCheckpoint) and callback.monitor:
            return callback.monitor, callback.mode
    return "val/loss", "min"


class ClosedLoopSuccess(Callback):
    """Closed-loop success in the simulator every few epochs, as training metrics to keep checkpoints by.

    A validation loss says little about closed-loop success (held-out loss did not rank the CPU candidates:
    docs/learning-on-cpu.md). Every ``every_n_epochs`` epochs, at the end of the training epoch, rank 0 rolls
    the policy out (the EMA weights when the run averages them, as `ExportPolicy` exports) for ``trials``
    episodes of ``task`` at ``level`` (`cage.evaluation.evaluate_policy`, the same starts and noise every
    time) and every rank logs:

    - ``eval/<task>/<level>/<stage>``: each stage's success rate (a learning curve in ``mlflow ui``);
    - ``eval/<task>/<level>/score``: their mean, the stage-wise progress (finer than one stage's rate over a
      few trials; monitor it to select);
    - ``eval/<task>/<level>/seconds``: what the evaluation cost.

    ``ModelCheckpoint(monitor="eval/transport/L0/score", mode="max", save_on_train_epoch_end=True)``
    then keeps the checkpoints that do the task best. Reports go to ``<run folder>/closed_loop/step-<N>``.
    Only for simulated tasks: real-robot data has no simulator to roll out in.

    Args:
        task: the simulator task (``cage.sim.TASKS``).
        every_n_epochs: epochs between two evaluations.
        trials: episodes per evaluation.
        level: the level to run (the training scene: L0).
        levels: the levels file that defines ``level``.
        seed: evaluation seed; 1, not `cage evaluate`'s 0, so that the final evaluation runs on other
            starts than the selection did.
        inference_interval: control steps between two predictions.
        ensemble_horizon: leading steps of each chunk in the temporal ensemble.
        max_steps: cut episodes after this many control steps (default: the task's).
        precision: the rollouts' inference precision, as `cage evaluate --precision` (a run that will be
            deployed in bf16 selects its checkpoints in bf16); bf16's weight copies exist during the
            evaluation only.
    """

    def __init__(
        self,
        task: str,
        every_n_epochs: int = 5,
        trials: int = 6,
        level: str = "L0",
        levels: str = "default",
        seed: int = 1,
        inference_interval: int = 1,
        ensemble_horizon: int = ENSEMBLE_HORIZON,
        max_steps: int | None = None,
        precision: InferencePrecision = "32-true",
    ) -> None:
        if every_n_epochs < 1 or trials < 1:
            raise ValueError(f"need every_n_epochs >= 1 and trials >= 1, got {every_n_epochs=} {trials=}")
        if precision not in get_args(InferencePrecision):
            raise ValueError(f"precision must be one of {get_args(InferencePrecision)}, got {precision!r}")
        self.precision = precision
        self.task, self.every_n_epochs, self.trials = task, every_n_epochs, trials
        self.level, self.levels, self.seed = level, levels, seed
        self.inference_interval, self.ensemble_horizon, self.max_steps = (
            inference_interval, ensemble_horizon, max_steps,
        )  # fmt: skip

    @property
    def prefix(self) -> str:
        return f"eval/{self.task}/{self.level}"

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        for callback in trainer.checkpoint_callbacks:
            every = getattr(callback, "_every_n_epochs", None)
            if callback.monitor and callback.monitor.startswith(self.prefix) and every != self.every_n_epochs:
                # On the epochs between two evaluations the metric does not exist, and ModelCheckpoint fails.
                raise ValueError(
                    f"ModelCheckpoint(monitor={callback.monitor!r}) checks every {every} epochs, "
                    f"ClosedLoopSuccess evaluates every {self.every_n_epochs}: give both the same "
                    "every_n_epochs"
                )

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if (
            trainer.sanity_checking
            or trainer.fast_dev_run
            or (trainer.current_epoch + 1) % self.every_n_epochs
        ):
            return  # a smoke run (fast_dev_run) does not spend minutes in rollouts
        metrics = self._evaluate(trainer, pl_module) if trainer.is_global_zero else None
        metrics = trainer.strategy.broadcast(metrics, src=0)
        for name, value in metrics.items():  # where ModelCheckpoint reads its monitor
            pl_module.log(name, value, on_step=False, on_epoch=True, batch_size=1, logger=False)
        # Recorded at the global step, as `cage curve` and `cage evaluate` record a checkpoint's success.
        for logger in trainer.loggers if trainer.is_global_zero else ():
            logger.log_metrics(metrics, step=trainer.global_step)

    def _evaluate(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> dict[str, float]:
        from cage.evaluation.closed_loop import evaluate_policy

        policy = pl_module
        for callback in trainer.callbacks:  # the weights ExportPolicy exports: any WeightAveraging's average
            if isinstance(callback, WeightAveraging) and callback._average_model is not None:
                policy = callback._average_model.module
        start = time.perf_counter()
        results = evaluate_policy(
            policy, self.task, run_directory(trainer) / "closed_loop" / f"step-{trainer.global_step}",
            level_names=[self.level], levels=self.levels, trials=self.trials, seed=self.seed,
            inference_interval=self.inference_interval, ensemble_horizon=self.ensemble_horizon,
            video=False, max_steps=self.max_steps, name=f"step {trainer.global_step}",
            precision=self.precision,
        )  # fmt: skip
        seconds = time.perf_counter() - start
        rates = {stage: float(results["success_rate"][self.level][stage]) for stage in results["stages"]}
        metrics = {f"{self.prefix}/{stage}": rate for stage, rate in rates.items()}
        metrics[f"{self.prefix}/score"] = sum(rates.values()) / len(rates)
        metrics[f"{self.prefix}/seconds"] = seconds
        rank_zero_info(
            f"closed loop at step {trainer.global_step}: "
            + ", ".join(f"{stage} {rate:.2f}" for stage, rate in rates.items())
            + f" over {self.trials} trials at {self.level} ({seconds:.0f} s)"
        )
        return metrics


def _run_reference(trainer: pl.Trainer) -> tracking.RunReference | None:
    """The MLflow run of a fit; None when it is not tracked."""
    logger = trainer.logger
    if not isinstance(logger, MLFlowLogger):
        return None
    return tracking.RunReference(logger._tracking_uri, logger.run_id, str(logger.experiment_id))
