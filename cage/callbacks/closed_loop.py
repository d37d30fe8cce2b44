"""Closed-loop success in the simulator during training, as a metric to keep checkpoints by."""

from __future__ import annotations

import time
from typing import get_args

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback, WeightAveraging
from lightning.pytorch.utilities import rank_zero_info

from cage.callbacks.run import run_directory
from cage.constants import ENSEMBLE_HORIZON, InferencePrecision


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
