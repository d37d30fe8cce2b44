"""EMA of the trainable weights with Diffusion Policy's warm-up."""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import WeightAveraging
from torch import nn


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
