"""The ``cage`` command.

- ``cage fit | validate | test | predict --config A.yaml [--config B.yaml ...]``: LightningCLI over
  any `DiffusionPolicy` and the shared `DemoDataModule`; several configs compose, later wins.
- ``cage describe --config ... [--json]``: parameter counts of the configured policy, built on the
  meta device (nothing downloaded, nothing loaded).
- ``cage data synthetic --out DIR --episodes N``: a small synthetic shard set.
- ``cage data generate --task transport --episodes 50 --out DIR [--workers 2]``: scripted expert
  demonstrations in the simulator's training scene (`cage.data.sources.sim`).
- ``cage evaluate --ckpt POLICY --task transport [--levels default] [--trials 15] --out DIR``: closed-loop
  evaluation in the simulator, stage-wise success per generalization level (`cage.evaluation`).
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import warnings
from pathlib import Path
from typing import Any

import torch
from jsonargparse import lazy_instance
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.loggers import MLFlowLogger

from cage.callbacks import ExportPolicy, TrackedConfig
from cage.data.datamodule import DemoDataModule
from cage.policies.base import DiffusionPolicy

EXTRA_COMMANDS = {
    "describe": "parameter counts of the configured policy (offline, meta device)",
    "data": "write data sets: `cage data {synthetic,generate} --out DIR --episodes N` (generate: --task)",
    "evaluate": "closed-loop evaluation in cage.sim: `cage evaluate --ckpt POLICY --task transport`",
}


def default_tracking_uri() -> str:
    """``MLFLOW_TRACKING_URI`` if set, else a sqlite file in the working directory.

    Explicit on purpose: Lightning's MLFlowLogger defaults to a file store that MLflow >= 3.13 refuses.
    """
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path.cwd() / 'mlflow.db'}"


class CageCLI(LightningCLI):
    """LightningCLI with cage's defaults: MLflow logging, config artifacts, policy export."""

    def __init__(self, args: list[str] | None = None, run: bool = True, **kwargs: Any) -> None:
        super().__init__(
            DiffusionPolicy,
            DemoDataModule,
            subclass_mode_model=True,
            save_config_callback=TrackedConfig,
            trainer_defaults={
                "default_root_dir": "runs",
                "logger": lazy_instance(
                    MLFlowLogger, experiment_name="cage", tracking_uri=default_tracking_uri()
                ),
                "callbacks": [ExportPolicy()],
            },
            args=args,
            run=run,
            **kwargs,
        )


class _MetaCLI(CageCLI):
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


def describe_main(argv: list[str]) -> int:
    as_json = "--json" in argv
    args = [a for a in argv if a != "--json"]
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: cage describe --config CONFIG [--config CONFIG ...] [--model.init_args.X V ...] [--json]"
        )
        return 0
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
        cli = _MetaCLI(args=args, run=False, seed_everything_default=False)
    report = describe(cli.model)
    if as_json:
        print(json.dumps(report, indent=2))
        return 0
    policy = type(cli.model).__name__
    width = max(len(n) for n in report["components"]) + 2
    print(f"{policy}: parameters per component")
    print(f"{'component':<{width}}{'trainable':>15}{'total':>15}")
    for name, counts in report["components"].items():
        print(f"{name:<{width}}{counts['trainable']:>15,}{counts['total']:>15,}")
    print(f"{'all':<{width}}{report['trainable']:>15,}{report['total']:>15,}")
    return 0


def data_main(argv: list[str]) -> int:
    from jsonargparse import CLI

    from cage.data.sources.sim import generate
    from cage.data.sources.synthetic import write_synthetic

    result = CLI({"synthetic": write_synthetic, "generate": generate}, args=argv, as_positional=False)
    if result is not None:
        print(result)
    return 0


def evaluate_main(argv: list[str]) -> int:
    """``cage evaluate --ckpt POLICY --task TASK [--levels default] [--trials 15] [--out DIR] ...``."""
    from jsonargparse import ArgumentParser

    from cage.evaluation import evaluate, format_table

    parser = ArgumentParser(prog="cage evaluate", description="Closed-loop evaluation in cage.sim per level.")
    parser.add_argument("--ckpt", required=True, help="exported policy folder (`cage fit`/`save_pretrained`)")
    # Every other option comes from evaluate's signature and docstring.
    parser.add_function_arguments(evaluate, skip={"policy_folder"})
    options = parser.parse_args(argv).as_dict()
    results = evaluate(options.pop("ckpt"), **options)
    print(format_table(results))
    return 0


def main(argv: list[str] | None = None) -> int:
    from_sys_argv = argv is None
    argv = sys.argv[1:] if from_sys_argv else list(argv)
    if argv and argv[0] == "describe":
        return describe_main(argv[1:])
    if argv and argv[0] == "data":
        return data_main(argv[1:])
    if argv and argv[0] == "evaluate":
        return evaluate_main(argv[1:])
    if not argv or argv[0] in ("-h", "--help"):
        print("cage: train and evaluate visuomotor diffusion policies\n")
        print("  cage {fit,validate,test,predict} --config CONFIG ...   (LightningCLI; `cage fit --help`)")
        for name, text in EXTRA_COMMANDS.items():
            print(f"  cage {name:<10} {text}")
        print()
        if not argv:
            return 2
    CageCLI(args=None if from_sys_argv else argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
