"""The ``cage`` command.

- ``cage fit | validate | test | predict --config A.yaml [--config B.yaml ...]``: LightningCLI over
  any `DiffusionPolicy` and the shared `DemoDataModule`; several configs compose, later wins.
- ``cage describe --config ... [--json]``: parameter counts of the configured policy, built on the
  meta device (nothing downloaded, nothing loaded).
- ``cage data synthetic --out DIR --episodes N``: a small synthetic shard set.
- ``cage data generate --task transport --episodes 50 --out DIR [--workers 2]``: scripted expert
  demonstrations in the simulator's training scene (`cage.data.sources.sim`).
- ``cage data positions --shards DIR --out FILE [--split train]``: the demonstrations' initial layouts,
  for ``cage evaluate --positions FILE``.
- ``cage export --ckpt RUN/checkpoints/last.ckpt [--out DIR]``: a training checkpoint as a policy folder
  (`cage.policies.checkpoint`), to evaluate any point of a run.
- ``cage evaluate --ckpt POLICY --task transport [--levels default] [--trials 15] --out DIR``: closed-loop
  evaluation in the simulator, stage-wise success per generalization level (`cage.evaluation`); the
  results are recorded on the policy's MLflow run, at the training step of its weights. POLICY: a
  folder, ``runs:/...`` or ``models:/...``.
- ``cage reliance --ckpt POLICY --shards DIR [--split val]``: how much the policy's denoising loss depends
  on each input (images per camera, proprioception), each swapped with another episode's
  (`cage.evaluation.reliance`).
- ``cage study list | run NAME [--preset smoke|cpu|paper] | report NAME``: the experiment registry's
  studies (`cage.study`), as nested MLflow runs, and their tables rebuilt from MLflow.
"""

from __future__ import annotations

import importlib
import json
import sys
import warnings
from pathlib import Path
from typing import Any

import torch
from jsonargparse import lazy_instance
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.loggers import MLFlowLogger

from cage.callbacks import ExportPolicy, SamplesPerSecond, TrackedConfig
from cage.data.datamodule import DemoDataModule
from cage.policies.base import DiffusionPolicy
from cage.tracking import check_tracking_uri, default_tracking_uri

EXTRA_COMMANDS = {
    "describe": "parameter counts of the configured policy (offline, meta device)",
    "data": "write data sets: `cage data {synthetic,generate} --out DIR --episodes N` (generate: --task); "
    "`cage data positions --shards DIR --out FILE`: the demonstrations' starts",
    "export": "a training checkpoint as a policy folder: `cage export --ckpt RUN/checkpoints/last.ckpt`",
    "evaluate": "closed-loop evaluation in cage.sim: `cage evaluate --ckpt POLICY --task transport`",
    "reliance": "which inputs a policy uses: `cage reliance --ckpt POLICY --shards DIR` (offline)",
    "study": "registry studies: `cage study list | run NAME [--preset smoke|cpu|paper] | report NAME`",
}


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
    from cage.evaluation.positions import demo_positions

    commands = {"synthetic": write_synthetic, "generate": generate, "positions": demo_positions}
    result = CLI(commands, args=argv, as_positional=False)
    if result is not None:
        print(result)
    return 0


def export_main(argv: list[str]) -> int:
    """``cage export --ckpt FILE.ckpt [--out DIR] [--weights average|current] [--shards DIR]``."""
    from jsonargparse import CLI

    from cage.policies.checkpoint import export_checkpoint

    folder = CLI(export_checkpoint, args=argv, as_positional=False, prog="cage export")
    print(f"Exported policy: {folder}")
    return 0


def evaluate_main(argv: list[str]) -> int:
    """``cage evaluate --ckpt POLICY --task TASK [--levels default] [--trials 15] [--out DIR] ...``."""
    from jsonargparse import ArgumentParser

    from cage import tracking
    from cage.evaluation import evaluate, format_table
    from cage.utils import safe_file_name

    parser = ArgumentParser(prog="cage evaluate", description="Closed-loop evaluation in cage.sim per level.")
    parser.add_argument(
        "--ckpt", required=True,
        help="exported policy: a folder, runs:/<run id>/policy or models:/<name>@<alias> "
        "(e.g. models:/transport.cage@best)",
    )  # fmt: skip
    parser.add_argument(
        "--track", type=bool, default=True,
        help="record the results on the MLflow run that trained the policy (when it has one)",
    )  # fmt: skip
    parser.add_argument(
        "--tracking_uri", type=str | None, default=None, help="MLflow store of runs:/ and models:/ URIs"
    )
    # Every other option comes from evaluate's signature and docstring.
    parser.add_function_arguments(evaluate, skip={"policy_folder"})
    options = parser.parse_args(argv).as_dict()
    ckpt, track, uri = options.pop("ckpt"), options.pop("track"), options.pop("tracking_uri")
    if options["out"] is None and ckpt.startswith(("runs:/", "models:/")):
        name = safe_file_name(ckpt.split(":/", 1)[1].replace("/", "-"))
        options["out"] = str(Path("outputs") / "evaluation" / name / options["task"])
    with tracking.resolve_policy(ckpt, uri) as (folder, run):
        if track and run is not None:
            tracking.check_tracking_uri(run.tracking_uri)  # before the rollouts, not after
        # Read before the rollouts, while a downloaded folder still exists.
        state = tracking.read_training_state(folder) if track and run is not None else None
        results = evaluate(folder, **options)
    print(format_table(results))
    if track and run is not None:
        step = tracking.log_evaluation(run, results, Path(results["settings"]["out"]), state)
        print(
            f"Logged to MLflow run {run.run_id} at {run.tracking_uri} "
            f"(metrics eval/{results['task']}/<level>/<stage> at step {step})"
        )
    return 0


def reliance_main(argv: list[str]) -> int:
    """``cage reliance --ckpt POLICY --shards DIR [--split val|train] [--windows 256] [--out FILE]``."""
    from jsonargparse import ArgumentParser

    from cage import tracking
    from cage.evaluation.reliance import format_reliance, policy_reliance

    parser = ArgumentParser(
        prog="cage reliance",
        description="Denoising loss of a policy with each input swapped with another episode's.",
    )
    parser.add_argument(
        "--ckpt", required=True, help="exported policy: a folder, runs:/<run id>/policy or models:/..."
    )
    parser.add_argument(
        "--tracking_uri", type=str | None, default=None, help="MLflow store of runs:/ and models:/ URIs"
    )
    parser.add_function_arguments(policy_reliance, skip={"policy_folder"})
    options = parser.parse_args(argv).as_dict()
    ckpt, uri = options.pop("ckpt"), options.pop("tracking_uri")
    with tracking.resolve_policy(ckpt, uri) as (folder, _):
        result = policy_reliance(folder, **options)
    print(format_reliance(result))
    return 0


def study_main(argv: list[str]) -> int:
    """``cage study list | run NAME [--preset P] [--force true] | report NAME [--preset P]``."""
    from jsonargparse import CLI

    from cage.study import list_studies, report_study, run_study

    commands = {"list": list_studies, "run": run_study, "report": report_study}
    result = CLI(commands, args=argv, as_positional=True)
    if isinstance(result, str):
        print(result)
    return 0


def main(argv: list[str] | None = None) -> int:
    from cage.study import RegistryError, StudyError
    from cage.tracking import TrackingError

    try:
        return _dispatch(argv)
    except (RegistryError, StudyError, TrackingError) as error:
        print(f"cage: error: {error}", file=sys.stderr)
        return 2


def _dispatch(argv: list[str] | None) -> int:
    from_sys_argv = argv is None
    argv = sys.argv[1:] if from_sys_argv else list(argv)
    if argv and argv[0] == "describe":
        return describe_main(argv[1:])
    if argv and argv[0] == "data":
        return data_main(argv[1:])
    if argv and argv[0] == "export":
        return export_main(argv[1:])
    if argv and argv[0] == "evaluate":
        return evaluate_main(argv[1:])
    if argv and argv[0] == "reliance":
        return reliance_main(argv[1:])
    if argv and argv[0] == "study":
        return study_main(argv[1:])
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
