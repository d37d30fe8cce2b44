"""The ``cage`` command.

- ``cage fit | validate | test | predict --config A.yaml [--config B.yaml ...]``: LightningCLI over
  any `DiffusionPolicy` and the shared `DemoDataModule`; several configs compose, later wins.
- ``cage describe --config ... [--json]``: parameter counts of the configured policy, built on the
  meta device (nothing downloaded, nothing loaded); ``--policy FOLDER``: of a policy folder's.
- ``cage data synthetic --out DIR --episodes N``: a small synthetic shard set.
- ``cage data generate --task transport --episodes 50 --out DIR [--workers 2]``: scripted expert
  demonstrations in the simulator's training scene (`cage.data.sources.sim`).
- ``cage data inspect --shards DIR [--episodes [0,3]] [--policy POLICY] [--out DIR]``: the data's summary
  (ranges, before and after the normalization), its problems by episode and frame, and pictures of what
  the network receives (`cage.data.inspect`).
- ``cage data positions --shards DIR --out FILE [--split train]``: the demonstrations' initial layouts,
  for ``cage evaluate --positions FILE``.
- ``cage data convert lerobot --root DIR --out DIR --cameras fixed=KEY,in_hand=KEY --state.position ...``:
  a LeRobot dataset folder (v2.1 / v3.0) as shards (`cage.data.sources.lerobot`).
- ``cage data convert rh20t --root DIR --out DIR [--cameras fixed=SERIAL,in_hand=SERIAL]``: RH20T / CAGE
  demo folders, filtered, aligned and in metres (`cage.data.sources.rh20t`).
- ``cage data convert folder --root DIR --out DIR``: a folder of episode folders in the plain layout any rig
  can write (`cage.data.sources.folder`).
- ``cage export --ckpt RUN/checkpoints/last.ckpt [--out DIR]``: a training checkpoint as a policy folder
  (`cage.policies.checkpoint`), to evaluate any point of a run.
- ``cage import official-cage --ckpt PATH --config CONFIG.yaml [--backbone DIR] --out DIR``: a checkpoint
  trained with the official CAGE code as a policy folder (`cage.policies.official`).
- ``cage evaluate --ckpt POLICY --task transport [--levels default] [--trials 15] --out DIR``: closed-loop
  evaluation in the simulator, stage-wise success per generalization level (`cage.evaluation`); the
  results are recorded on the policy's MLflow run, at the training step of its weights. POLICY: a
  folder, ``runs:/...`` or ``models:/...``.
- ``cage evaluate robot positions --task transport --out DIR`` and ``cage evaluate robot score --policy POLICY
  --task transport --level L1_bg --out DIR``: a real robot's evaluation, test positions drawn beforehand and
  stages entered by the operator, into the simulator's report format (`cage.evaluation.robot`).
- ``cage curve --run RUN --task transport [--trials 6]``: the learning curve, closed-loop success of the
  checkpoints a run kept against training steps (`cage.evaluation.curve`), logged on the run.
- ``cage reliance --ckpt POLICY --shards DIR [--split val]``: how much the policy's denoising loss depends
  on each input (images per camera, proprioception), each swapped with another episode's
  (`cage.evaluation.reliance`).
- ``cage replay --policy POLICY --shards DIR [--episodes [0,3]] [--out DIR]``: open-loop replay, the sampled
  chunks on recorded observations against the demonstration and a hold-still chunk, with a check that the
  policy reads its images (`cage.evaluation.replay`).
- ``cage deploy --policy POLICY --robot sim --task transport``: the deployment runtime (`cage.deploy`): a
  fixed-rate control loop with the policy in its own process, end to end against the simulator.
- ``cage study list | run NAME [--preset smoke|cpu|paper] | report NAME``: the experiment registry's
  studies (`cage.study`), as nested MLflow runs, and their tables rebuilt from MLflow.
"""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path
from typing import Any

from cage.training import CageCLI, MetaCLI, describe
from cage.utils import limit_threads

EXTRA_COMMANDS = {
    "describe": "parameter counts of the configured policy (offline, meta device)",
    "data": "write data sets: `cage data {synthetic,generate} --out DIR --episodes N` (generate: --task); "
    "`cage data positions --shards DIR --out FILE`: the demonstrations' starts; "
    "`cage data inspect --shards DIR [--policy POLICY]`: summary, problems and pictures of the inputs; "
    "`cage data convert lerobot --root DIR --out DIR --cameras NAME=KEY,... --state.position ...`; "
    "`cage data convert folder --root DIR --out DIR` (a folder per episode: frames, proprio, action); "
    "`cage data convert rh20t --root DIR --out DIR` (RH20T / CAGE demo folders)",
    "export": "a training checkpoint as a policy folder: `cage export --ckpt RUN/checkpoints/last.ckpt`",
    "import": "a checkpoint of the official CAGE code as a policy folder: "
    "`cage import official-cage --ckpt PATH --config CONFIG.yaml --out DIR`",
    "evaluate": "closed-loop evaluation in cage.sim: `cage evaluate --ckpt POLICY --task transport`",
    "curve": "closed-loop success of a run's kept checkpoints: `cage curve --run RUN --task transport`",
    "reliance": "which inputs a policy uses: `cage reliance --ckpt POLICY --shards DIR` (offline)",
    "replay": "open-loop replay on recorded episodes: `cage replay --policy POLICY --shards DIR`",
    "deploy": "a policy on a robot, inference in its own process: `cage deploy --policy P --robot sim`",
    "study": "registry studies: `cage study list | run NAME [--preset smoke|cpu|paper] | report NAME`",
}


THREADS_HELP = (
    "CPU threads for torch and the software renderer (default: all cores); beside a training on a small "
    "machine, give each job its share"
)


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


def data_main(argv: list[str]) -> int:
    from jsonargparse import CLI

    if argv and argv[0] == "inspect":
        return inspect_main(argv[1:])

    from cage.data.sources.folder import convert_folder
    from cage.data.sources.lerobot import convert_lerobot
    from cage.data.sources.rh20t import convert_rh20t
    from cage.data.sources.sim import generate
    from cage.data.sources.synthetic import write_synthetic
    from cage.evaluation.positions import demo_positions

    commands = {
        "synthetic": write_synthetic,
        "generate": generate,
        "positions": demo_positions,
        "convert": {"lerobot": convert_lerobot, "folder": convert_folder, "rh20t": convert_rh20t},
    }
    result = CLI(commands, args=argv, as_positional=False)
    if result is not None:
        print(result)
    return 0


def inspect_main(argv: list[str]) -> int:
    """``cage data inspect --shards DIR [--episodes [0,3]] [--policy POLICY] [--out DIR]``."""
    from jsonargparse import ArgumentParser

    from cage.data.inspect import format_inspection, inspect_shards

    parser = ArgumentParser(
        prog="cage data inspect",
        description="A shard set's summary and problems, and pictures of what the network receives from it.",
    )
    parser.add_function_arguments(inspect_shards)
    document = inspect_shards(**parser.parse_args(argv).as_dict())
    print(format_inspection(document))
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


def evaluate_main(argv: list[str]) -> int:
    """``cage evaluate --ckpt POLICY --task TASK [--levels default] [--trials 15] [--out DIR] ...``."""
    from jsonargparse import ArgumentParser

    if argv and argv[0] == "robot":
        return robot_main(argv[1:])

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
    parser.add_argument("--threads", type=int | None, default=None, help=THREADS_HELP)
    # Every other option comes from evaluate's signature and docstring.
    parser.add_function_arguments(evaluate, skip={"policy_folder"})
    options = parser.parse_args(argv).as_dict()
    limit_threads(options.pop("threads"))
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


def robot_main(argv: list[str]) -> int:
    """``cage evaluate robot positions --task T [--trials 15] [--seed 500] --out DIR`` and
    ``cage evaluate robot score --policy POLICY --task T --level L [--positions FILE] --out DIR``."""
    from jsonargparse import ArgumentParser

    from cage import tracking
    from cage.evaluation import format_table
    from cage.evaluation.robot import positions_table, robot_positions, score_trials
    from cage.policies.folder import policy_on_meta

    if argv and argv[0] == "positions":
        parser = ArgumentParser(
            prog="cage evaluate robot positions", description="Test positions, drawn beforehand."
        )
        parser.add_function_arguments(robot_positions)
        options = parser.parse_args(argv[1:]).as_dict()
        print(positions_table(robot_positions(**options)), end="")
        print(
            f"Wrote positions.json, positions.csv and positions.png (the map to place objects by) to "
            f"{options['out']}"
        )
        return 0
    if not argv or argv[0] != "score":
        print(robot_main.__doc__.replace("``", ""))
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    parser = ArgumentParser(
        prog="cage evaluate robot score", description="Operator-scored trials of one level."
    )
    parser.add_argument(
        "--policy", required=True, help="the evaluated policy: a folder, runs:/... or models:/..."
    )
    parser.add_argument(
        "--track", type=bool, default=True, help="record the results on the policy's MLflow run"
    )
    parser.add_argument(
        "--tracking_uri", type=str | None, default=None, help="MLflow store of runs:/ and models:/"
    )
    parser.add_function_arguments(score_trials, skip={"policy", "policy_info", "stdin", "stdout"})
    options = parser.parse_args(argv[1:]).as_dict()
    policy, track, uri = options.pop("policy"), options.pop("track"), options.pop("tracking_uri")
    with tracking.resolve_policy(policy, uri) as (folder, run):
        info = {"name": Path(folder).name, "folder": str(Path(folder).resolve())}
        state = tracking.read_training_state(folder) if track and run is not None else None
        results = score_trials(policy_on_meta(Path(folder)), policy_info=info, **options)
    print(format_table(results))
    if track and run is not None:
        step = tracking.log_evaluation(run, results, Path(options["out"]), state)
        print(f"Logged to MLflow run {run.run_id} at {run.tracking_uri} (step {step})")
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


def _run_on_policy(
    argv: list[str], prog: str, description: str, function: Any, flag: str = "--ckpt"
) -> tuple[Any, dict[str, Any]]:
    """Parse and run a command that calls ``function(policy_folder, **options)`` on one exported policy.

    The policy comes from ``flag`` (a folder, ``runs:/`` or ``models:/``, resolved against
    ``--tracking_uri``); ``--threads`` limits torch; every other option is ``function``'s own.

    Returns:
        ``function``'s result and the options it was given.
    """
    from jsonargparse import ArgumentParser

    from cage import tracking

    parser = ArgumentParser(prog=prog, description=description)
    parser.add_argument(
        flag, required=True, help="exported policy: a folder, runs:/<run id>/policy or models:/..."
    )
    parser.add_argument(
        "--tracking_uri", type=str | None, default=None, help="MLflow store of runs:/ and models:/ URIs"
    )
    parser.add_argument("--threads", type=int | None, default=None, help=THREADS_HELP)
    parser.add_function_arguments(function, skip={"policy_folder"})
    options = parser.parse_args(argv).as_dict()
    limit_threads(options.pop("threads"))
    policy, uri = options.pop(flag.lstrip("-")), options.pop("tracking_uri")
    with tracking.resolve_policy(policy, uri) as (folder, _):
        return function(folder, **options), options


def reliance_main(argv: list[str]) -> int:
    """``cage reliance --ckpt POLICY --shards DIR [--split val|train] [--windows 256] [--out FILE]``."""
    from cage.evaluation.reliance import format_reliance, policy_reliance

    result, _ = _run_on_policy(
        argv,
        "cage reliance",
        "Denoising loss of a policy with each input swapped with another episode's.",
        policy_reliance,
    )
    print(format_reliance(result))
    return 0


def replay_main(argv: list[str]) -> int:
    """``cage replay --policy POLICY --shards DIR [--episodes [0,3]] [--out DIR] [--threads N]``."""
    from cage.evaluation.replay import format_replay, policy_replay

    document, options = _run_on_policy(
        argv,
        "cage replay",
        "Sampled chunks on recorded episodes against the demonstrated ones (open loop).",
        policy_replay,
        flag="--policy",
    )
    print(format_replay(document))
    if options.get("out"):
        print(f"Wrote {options['out']}/replay.json and a plot per episode")
    return 0


def curve_main(argv: list[str]) -> int:
    """``cage curve --run RUN --task TASK [--trials 6] [--level L0] [--out DIR] [--threads N]``."""
    from jsonargparse import ArgumentParser

    from cage.evaluation.curve import format_curve, learning_curve

    parser = ArgumentParser(
        prog="cage curve", description="Closed-loop success of a run's checkpoints against steps."
    )
    parser.add_argument("--threads", type=int | None, default=None, help=THREADS_HELP)
    parser.add_function_arguments(learning_curve)
    options = parser.parse_args(argv).as_dict()
    limit_threads(options.pop("threads"))
    document = learning_curve(**options)
    print(format_curve(document))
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


# What a user's input can raise: a missing path, a bad shard or level file, an unreachable tracking
# server, a checkpoint of another policy class. Each of cage's messages names the file and the field.
USER_ERRORS = (OSError, ValueError, KeyError, TypeError, ImportError, EOFError)
DEBUG_FLAG, DEBUG_VARIABLE = "--debug", "CAGE_DEBUG"


def main(argv: list[str] | None = None) -> int:
    """Run a ``cage`` command; a user's error is one line on stderr and exit status 2, no traceback.

    ``--debug`` (anywhere on the command line) or ``CAGE_DEBUG=1`` lets the exception through instead.
    """
    from cage.study import RegistryError, StudyError
    from cage.tracking import TrackingError

    args = sys.argv[1:] if argv is None else list(argv)
    debug = DEBUG_FLAG in args or os.environ.get(DEBUG_VARIABLE, "") not in ("", "0")
    try:
        return _dispatch(
            [a for a in args if a != DEBUG_FLAG], from_sys_argv=argv is None and DEBUG_FLAG not in args
        )
    except (RegistryError, StudyError, TrackingError, *USER_ERRORS) as error:
        if debug:
            raise
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"cage: error: {message}", file=sys.stderr)
        print(f"cage: ({DEBUG_FLAG} or {DEBUG_VARIABLE}=1 shows the traceback)", file=sys.stderr)
        return 2


def _dispatch(argv: list[str], from_sys_argv: bool = False) -> int:
    if argv and argv[0] == "describe":
        return describe_main(argv[1:])
    if argv and argv[0] == "data":
        return data_main(argv[1:])
    if argv and argv[0] == "export":
        return export_main(argv[1:])
    if argv and argv[0] == "evaluate":
        return evaluate_main(argv[1:])
    if argv and argv[0] == "import":
        return import_main(argv[1:])
    if argv and argv[0] == "curve":
        return curve_main(argv[1:])
    if argv and argv[0] == "reliance":
        return reliance_main(argv[1:])
    if argv and argv[0] == "replay":
        return replay_main(argv[1:])
    if argv and argv[0] == "study":
        return study_main(argv[1:])
    if argv and argv[0] == "deploy":
        return deploy_main(argv[1:])
    if not argv or argv[0] in ("-h", "--help"):
        print("cage: train and evaluate visuomotor diffusion policies\n")
        print("  cage {fit,validate,test,predict} --config CONFIG ...   (LightningCLI; `cage fit --help`)")
        for name, text in EXTRA_COMMANDS.items():
            print(f"  cage {name:<10} {text}")
        print()
        if not argv:
            return 2
    # LightningCLI warns when handed arguments that are also on the real command line.
    CageCLI(args=None if from_sys_argv else argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
