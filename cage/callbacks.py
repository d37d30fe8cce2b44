"""Training callbacks: EMA with Diffusion Policy's warm-up, config saving, policy export."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, WeightAveraging
from lightning.pytorch.cli import SaveConfigCallback
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_info

CONFIG_FILENAME = "config.yaml"


class DiffusionEMA(WeightAveraging):
    """EMA of the weights with Diffusion Policy's warm-up, used for validation and export.

    decay = 1 - (1 + step / inv_gamma) ** -power, clamped to [min_decay, max_decay]: the average
    follows the weights closely early on and slows down as training settles (DP's ``EMAModel``;
    Lightning's ``EMAWeightAveraging`` uses a fixed decay). The official CAGE code has no EMA.

    Note: ``AveragedModel`` copies the whole module, frozen DINOv2 base included (memory cost of one
    more copy of the backbone).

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
        super().__init__(device=device, use_buffers=True, avg_fn=self._ema)

    def decay(self, step: int | torch.Tensor) -> torch.Tensor:
        """Decay applied at the update after ``step`` earlier averaged updates (DP's step counting)."""
        step = torch.as_tensor(step, dtype=torch.float64) - 1
        value = 1.0 - (1.0 + step.clamp(min=0) / self.inv_gamma) ** -self.power
        return torch.where(step <= 0, torch.zeros_like(value), value).clamp(self.min_decay, self.max_decay)

    def _ema(self, averaged: torch.Tensor, current: torch.Tensor, num_averaged: torch.Tensor) -> torch.Tensor:
        decay = self.decay(num_averaged).to(averaged.dtype)
        return averaged * decay + current * (1.0 - decay)


def run_directory(trainer: pl.Trainer) -> Path:
    """Local folder of this run: ``<default_root_dir>/<experiment id>/<run id>`` under MLflow.

    The same folder Lightning's ModelCheckpoint picks when the logger has no local save_dir.
    """
    logger = trainer.logger
    if isinstance(logger, MLFlowLogger):
        return Path(trainer.default_root_dir) / str(logger.experiment_id) / str(logger.run_id)
    return Path(trainer.log_dir or trainer.default_root_dir)


class TrackedConfig(SaveConfigCallback):
    """Writes the resolved config into the run folder and logs it as an MLflow artifact.

    Replaces LightningCLI's default, which asserts on a non-file MLflow tracking URI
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
        if isinstance(trainer.logger, MLFlowLogger):
            trainer.logger.experiment.log_artifact(trainer.logger.run_id, str(path))


class ExportPolicy(Callback):
    """At the end of fit, exports the (EMA) policy to ``<run folder>/policy`` and logs it to MLflow.

    Args:
        dirname: name of the export folder inside the run folder.
    """

    def __init__(self, dirname: str = "policy") -> None:
        self.dirname = dirname
        self.export_dir: Path | None = None

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.fast_dev_run or not trainer.is_global_zero:
            return
        run_dir = run_directory(trainer)
        config = run_dir / CONFIG_FILENAME
        extra = {CONFIG_FILENAME: config.read_text()} if config.is_file() else None
        self.export_dir = pl_module.save_pretrained(run_dir / self.dirname, extra_files=extra)
        logger = trainer.logger
        if isinstance(logger, MLFlowLogger):
            logger.experiment.log_artifacts(logger.run_id, str(self.export_dir), artifact_path=self.dirname)
            rank_zero_info(
                f"MLflow run {logger.run_id} (experiment {logger.experiment_id}) at {logger._tracking_uri}"
            )
        rank_zero_info(f"Exported policy: {self.export_dir}")
