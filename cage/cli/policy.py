"""Commands on a policy as a whole: ``cage describe``, ``cage export``, ``cage import``, ``cage deploy``."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from cage.training import MetaCLI, describe


def describe_main(argv: list[str]) -> int:
    as_json = "--json" in argv
    args = [a for a in argv if a != "--json"]
    if not args or args[0] in ("-h", "--help"):
        print(
            "usage: cage describe --config CONFIG [--config CONFIG ...] [--model.init_args.X V ...] "
            "[--json]\n       cage describe --policy FOLDER [--json]   (a policy folder)"
        )
        return 0
    if args[0] == "--policy" and len(args) == 2:
        from cage.policies.folder import policy_on_meta

        model = policy_on_meta(Path(args[1]))
    else:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
            model = MetaCLI(args=args, run=False, seed_everything_default=False).model
    report = describe(model)
    if as_json:
        print(json.dumps(report, indent=2))
        return 0
    policy = type(model).__name__
    width = max(len(n) for n in report["components"]) + 2
    print(f"{policy}: parameters per component")
    print(f"{'component':<{width}}{'trainable':>15}{'total':>15}")
    for name, counts in report["components"].items():
        print(f"{name:<{width}}{counts['trainable']:>15,}{counts['total']:>15,}")
    print(f"{'all':<{width}}{report['trainable']:>15,}{report['total']:>15,}")
    return 0


def export_main(argv: list[str]) -> int:
    """``cage export --ckpt FILE.ckpt [--out DIR] [--weights average|current] [--shards DIR]``."""
    from jsonargparse import CLI

    from cage.policies.checkpoint import export_checkpoint

    folder = CLI(export_checkpoint, args=argv, as_positional=False, prog="cage export")
    print(f"Exported policy: {folder}")
    return 0


def import_main(argv: list[str]) -> int:
    """``cage import official-cage --ckpt PATH --config CONFIG.yaml [--backbone NAME_OR_DIR] --out DIR``."""
    from jsonargparse import ArgumentParser

    from cage.policies.official import import_official_cage

    if not argv or argv[0] != "official-cage":
        print("usage: cage import official-cage --ckpt PATH --config CONFIG.yaml [--backbone DIR] --out DIR")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    # A plain parser: --config is the official YAML here, not a config file of this command.
    parser = ArgumentParser(prog="cage import official-cage", description="An official CAGE checkpoint.")
    parser.add_function_arguments(import_official_cage)
    folder = import_official_cage(**parser.parse_args(argv[1:]).as_dict())
    print(f"Imported policy: {folder}")
    return 0


def deploy_main(argv: list[str]) -> int:
    """``cage deploy --policy POLICY --robot sim --task transport [--config.hz 10] ...``."""
    from typing import Literal

    from jsonargparse import ArgumentParser

    from cage import tracking
    from cage.deploy.runtime import DeployConfig, format_summary
    from cage.deploy.session import deploy_sim

    parser = ArgumentParser(prog="cage deploy", description="Run a policy on a robot at a fixed rate.")
    parser.add_argument(
        "--policy", required=True, help="a policy folder, runs:/<run id>/policy or models:/..."
    )
    parser.add_argument("--robot", type=Literal["sim"], default="sim", help="the hardware: sim (cage.sim)")
    parser.add_argument(
        "--tracking_uri", type=str | None, default=None, help="MLflow store of runs:/ and models:/"
    )
    parser.add_function_arguments(deploy_sim, skip={"policy_folder"})
    options = parser.parse_args(argv).as_dict()
    policy, uri = options.pop("policy"), options.pop("tracking_uri")
    options.pop("robot")
    if options.get("config") is not None:
        options["config"] = DeployConfig(**options["config"])
    with tracking.resolve_policy(policy, uri) as (folder, _):
        document = deploy_sim(folder, **options)
    print(format_summary(document["summary"]))
    print(
        "stages: " + ", ".join(f"{stage} {'yes' if ok else 'no'}" for stage, ok in document["stages"].items())
    )
    print(f"Wrote {document['log_file']}")
    return 0 if document["summary"]["error"] is None else 1
