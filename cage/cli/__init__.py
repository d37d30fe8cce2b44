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
- ``cage study list | members NAME | run NAME [--preset smoke|cpu|paper] [--members [A, B]] [--seeds [0, 1]]
  | report NAME``: the experiment registry's studies (`cage.study`), as nested MLflow runs (a share of the
  members per process with ``--members``, a run per seed with ``--seeds``), and their tables rebuilt
  from MLflow.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

from cage.cli import data, evaluation, policy
from cage.training import CageCLI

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
    "study": "registry studies: `cage study list | members NAME | run NAME [--preset smoke|cpu|paper] "
    "[--members [A, B]] [--seeds [0, 1, 2]] | report NAME`",
}


def study_main(argv: list[str]) -> int:
    """``cage study list | members NAME | run NAME [--preset P] [--force true] [--members [A, B]]
    [--seeds [0, 1]] | report NAME [--preset P]``."""
    from jsonargparse import CLI

    from cage.study import list_studies, report_study, run_study, study_members

    commands = {"list": list_studies, "members": study_members, "run": run_study, "report": report_study}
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
    commands: dict[str, Callable[[list[str]], int]] = {
        "describe": policy.describe_main,
        "data": data.data_main,
        "export": policy.export_main,
        "import": policy.import_main,
        "evaluate": evaluation.evaluate_main,
        "curve": evaluation.curve_main,
        "reliance": evaluation.reliance_main,
        "replay": evaluation.replay_main,
        "deploy": policy.deploy_main,
        "study": study_main,
    }
    if argv and argv[0] in commands:
        return commands[argv[0]](argv[1:])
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
