"""Commands that evaluate a policy: ``cage evaluate`` (and ``evaluate robot``), ``cage curve``,
``cage reliance``, ``cage replay``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cage.utils import limit_threads

THREADS_HELP = (
    "CPU threads for torch and the software renderer (default: all cores); beside a training on a small "
    "machine, give each job its share"
)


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
        # What scores.json checks a resumed session by: a downloaded folder is temporary, its URI names it,
        # and the run tells the policies an alias (models:/...@best) pointed at apart.
        downloaded = policy.startswith(("runs:/", "models:/"))
        info = {"name": Path(folder).name, "folder": policy if downloaded else str(Path(folder).resolve())}
        if run is not None:
            info["run_id"] = run.run_id
        state = tracking.read_training_state(folder) if track and run is not None else None
        results = score_trials(policy_on_meta(Path(folder)), policy_info=info, **options)
    print(format_table(results))
    if track and run is not None:
        step = tracking.log_evaluation(run, results, Path(options["out"]), state)
        print(f"Logged to MLflow run {run.run_id} at {run.tracking_uri} (step {step})")
    return 0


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
