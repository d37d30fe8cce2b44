"""The Lightning CLI of ``cage fit | validate | test | predict``, and the policy summary of ``cage describe``.

`CageCLI` is LightningCLI over any `DiffusionPolicy` and the shared `DemoDataModule`, with cage's defaults
(MLflow logging, policy export and registration). Both the ``cage`` command (`cage.cli`) and the study
runner (`cage.study.runner`) build it, so it lives in neither.
"""

from __future__ import annotations

import importlib
from typing import Any

import torch
from jsonargparse import lazy_instance
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities import rank_zero_warn

from cage.callbacks import ExportPolicy, SamplesPerSecond, TrackedConfig
from cage.constants import SIM_GENERATOR
from cage.data.datamodule import DemoDataModule
from cage.data.manifest import resolve_shards
from cage.policies.base import DiffusionPolicy
from cage.tracking import check_tracking_uri, default_tracking_uri


class CageCLI(LightningCLI):
    """LightningCLI with cage's defaults: MLflow logging (config, tags, metrics, checkpoints), policy
    export and registration. An unreachable tracking server fails before anything runs."""

    def __init__(self, args: list[str] | None = None, run: bool = True, **kwargs: Any) -> None:
        super().__init__(
            DiffusionPolicy,
            DemoDataModule,
            subclass_mode_model=True,
            save_config_callback=TrackedConfig,
            trainer_defaults={
                "default_root_dir": "runs",
                "logger": lazy_instance(
                    MLFlowLogger, experiment_name="cage", tracking_uri=default_tracking_uri(), log_model=True
                ),
                "callbacks": [SamplesPerSecond(), ExportPolicy()],
            },
            args=args,
            run=run,
            **kwargs,
        )

    def instantiate_classes(self) -> None:
        super().instantiate_classes()
        for logger in self.trainer.loggers:
            if isinstance(logger, MLFlowLogger):
                check_tracking_uri(logger._tracking_uri)

    def before_fit(self) -> None:
        # Demonstrations of cage's simulator that an older expert wrote: trainable, but the policy learns
        # motions the expert no longer makes (a study refuses them).
        shard_set = resolve_shards(self.datamodule.shards)
        source = shard_set.manifest.get("source")
        if not isinstance(source, dict) or source.get("generator") != SIM_GENERATOR:
            return  # converted or hand-written demonstrations: nothing to compare with
        from cage.data.sources.sim import outdated
        from cage.sim import TASKS

        reason = outdated(source)
        if reason is not None:
            task = source.get("task") if source.get("task") in TASKS else "TASK"
            rank_zero_warn(
                f"{shard_set.manifest_path}: {reason}; `cage data generate --task {task} --out DIR` writes "
                "the current expert's demonstrations"
            )


class MetaCLI(CageCLI):
    """Parses exactly like `CageCLI` but builds only the model, on the meta device."""

    def instantiate_classes(self) -> None:
        # Only the model: the trainer's logger would open the MLflow store.
        config = self.config["model"]
        module_name, _, class_name = config["class_path"].rpartition(".")
        policy_cls = getattr(importlib.import_module(module_name), class_name)
        with torch.device("meta"):
            self.model = policy_cls(**config["init_args"].as_dict())


def describe(model: torch.nn.Module) -> dict[str, Any]:
    """Trainable and total parameters per top-level component and overall (shared tensors once)."""
    components: dict[str, dict[str, int]] = {}
    seen: set[int] = set()
    for name, child in model.named_children():
        counts = {"trainable": 0, "total": 0}
        for param in child.parameters():
            if id(param) in seen:
                continue
            seen.add(id(param))
            counts["total"] += param.numel()
            counts["trainable"] += param.numel() if param.requires_grad else 0
        if counts["total"]:
            components[name] = counts
    for name, param in model.named_parameters(recurse=False):
        n = param.numel()
        components[name] = {"trainable": n if param.requires_grad else 0, "total": n}
    return {
        "components": components,
        "trainable": sum(c["trainable"] for c in components.values()),
        "total": sum(c["total"] for c in components.values()),
    }
