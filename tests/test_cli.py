"""`cage` through its command line: fit with fast_dev_run, a short real fit with export, config errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from cage import constants as K
from cage.cli import main
from cage.policies import DiffusionPolicy
from cage.tracking import read_training_state
from tests.conftest import TINY, TRANSPORT, assert_same_bounds


def fit_args(shards: Path, *extra: str) -> list[str]:
    return ["fit", "--config", TRANSPORT, "--config", TINY, "--data.shards", str(shards), *extra]


def test_fast_dev_run_through_cli(synthetic_shards: Path, tmp_path: Path) -> None:
    code = main(
        fit_args(
            synthetic_shards, "--trainer.fast_dev_run", "true", "--trainer.default_root_dir", str(tmp_path)
        )
    )
    assert code == 0


def test_a_users_error_is_one_line_naming_the_culprit(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    missing = tmp_path / "nope"
    assert main(fit_args(missing, "--trainer.fast_dev_run", "true")) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert (
        lines[0]
        == f"cage: error: {missing} does not exist (data.shards: a shard folder, a glob or a pattern)"
    )
    assert len(lines) == 2 and "--debug" in lines[1]
    assert main(["evaluate", "--ckpt", str(missing), "--task", "transport"]) == 2  # not a policy folder
    assert "config.json" in capsys.readouterr().err
    monkeypatch.setenv("CAGE_DEBUG", "1")
    with pytest.raises(FileNotFoundError):
        main(["evaluate", "--ckpt", str(missing), "--task", "transport"])


def test_fit_exports_a_policy_that_reloads(synthetic_shards: Path, tmp_path: Path) -> None:
    assert main(
        fit_args(
            synthetic_shards,
            "--trainer.max_epochs", "1",
            "--trainer.limit_train_batches", "3",
            "--trainer.check_val_every_n_epoch", "1",
            "--trainer.limit_val_batches", "1",
            "--trainer.default_root_dir", str(tmp_path),
        )
    ) == 0  # fmt: skip
    exported = list(tmp_path.glob("*/*/policy"))
    assert len(exported) == 1, f"expected one exported policy under {tmp_path}, found {exported}"
    folder = exported[0]
    for name in ("config.json", "model.safetensors", "normalizer.json", "manifest.json", "config.yaml"):
        assert (folder / name).is_file(), name
    assert read_training_state(folder)["global_step"] == 3  # the fit took its steps
    assert list(folder.parent.glob("checkpoints/*.ckpt")), "Lightning checkpoints are written too"

    # Lightning checkpoints load without unpickling objects, and the CLI resumes and validates from them.
    last = folder.parent / "checkpoints" / "last.ckpt"
    checkpoint = torch.load(last, weights_only=True, map_location="cpu")
    assert "current_model_state" in checkpoint  # EMA: averaged weights in state_dict, live ones beside
    assert main(fit_args(synthetic_shards, "--trainer.max_epochs", "2", "--trainer.limit_train_batches", "3",
                  "--trainer.limit_val_batches", "1", "--trainer.default_root_dir", str(tmp_path / "resumed"),
                  "--ckpt_path", str(last))) == 0  # fmt: skip
    (resumed,) = (tmp_path / "resumed").glob("*/*/policy")
    assert read_training_state(resumed)["global_step"] == 6  # 3 restored + 3 more
    assert main(["validate", "--config", TRANSPORT, "--config", TINY, "--data.shards", str(synthetic_shards),
          "--trainer.limit_val_batches", "1", "--trainer.default_root_dir", str(tmp_path / "validate"),
          "--ckpt_path", str(last)]) == 0  # fmt: skip

    policy = DiffusionPolicy.from_pretrained(folder)
    normalizer = json.loads((folder / "normalizer.json").read_text())
    assert_same_bounds(policy.action_codec.bounds(), normalizer)
    # Bounds come from the data (manifest statistics), not the code's defaults.
    assert normalizer["workspace_low"] != [0.0, -0.5, 0.0]

    frames = torch.randint(0, 255, (2, policy.obs_horizon, 40, 50, 3), dtype=torch.uint8)
    pose = torch.tensor([0.5, 0.0, 0.2, 1, 0, 0, 0, 1, 0, 0.05])
    obs = {K.IMAGES: {c: frames for c in policy.cameras}, K.PROPRIO: pose.expand(2, policy.obs_horizon, 10)}
    actions = policy.predict_action(obs)
    assert actions.shape == (2, policy.action_horizon, 10)
    assert torch.isfinite(actions).all()


def test_unknown_config_key_is_one_clear_error(synthetic_shards: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit):
        main(fit_args(synthetic_shards, "--model.init_args.lora_rnak", "8", "--trainer.fast_dev_run", "true"))
    assert "lora_rnak" in capsys.readouterr().err


def test_unknown_key_in_a_config_file_names_it(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("data:\n  batch_sise: 8\n")
    with pytest.raises(SystemExit):
        main(["fit", "--config", TRANSPORT, "--config", str(bad), "--print_config"])
    assert "batch_sise" in capsys.readouterr().err


def test_print_config_shows_every_knob(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", TRANSPORT, "--print_config"])
    assert exit_info.value.code in (0, None)
    out = capsys.readouterr().out
    for knob in ("lora_rank", "perceiver_layers", "unet_down_dims", "num_inference_steps", "color_jitter"):
        assert knob in out


def test_data_synthetic_command(tmp_path: Path) -> None:
    out = tmp_path / "syn"
    assert (
        main(
            ["data", "synthetic", "--out", str(out), "--episodes", "2", "--frames", "6", "--image_size", "32"]
        )
        == 0
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["num_episodes"] == 2


@pytest.mark.skipif(sys.platform != "linux", reason="gloo DDP test is run on Linux CI")
def test_ddp_two_processes_on_cpu(synthetic_shards: Path, tmp_path: Path) -> None:
    """2-process gloo DDP over an odd number of episodes finishes (no hang from unequal batches)."""
    import subprocess

    cage = Path(sys.executable).parent / "cage"
    cmd = [
        str(cage),
        *fit_args(synthetic_shards),
        "--trainer.strategy", "ddp",
        "--trainer.devices", "2",
        "--trainer.max_epochs", "2",
        "--trainer.limit_val_batches", "1",
        "--data.num_workers", "1",
        "--trainer.default_root_dir", str(tmp_path),
    ]  # fmt: skip
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-4000:]
    (folder,) = tmp_path.glob("*/*/policy")
    # 4 training episodes of 12 frames at batch 4 over 2 ranks: 6 steps an epoch
    assert read_training_state(folder)["global_step"] == 12


def test_no_import_circle_between_the_command_the_training_cli_and_the_studies() -> None:
    import subprocess
    import sys

    code = (
        "import sys, cage.training, cage.study, cage.study.runner\n"
        "print(sorted(m for m in ('cage.cli', 'cage.study') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["['cage.study']"]  # cage.cli (the dispatcher) is imported by nothing below it


def test_a_fit_without_a_length_is_one_clear_error(synthetic_shards: Path, tmp_path: Path, capsys) -> None:
    """The cosine schedule needs the number of steps: a fit bounded only by max_time has none."""
    code = main(fit_args(synthetic_shards, "--trainer.max_epochs", "-1", "--trainer.max_time", "00:00:01:00",
                         "--trainer.default_root_dir", str(tmp_path)))  # fmt: skip
    assert code == 2 and "set trainer.max_epochs or trainer.max_steps" in capsys.readouterr().err


def test_make_demo_runs_again_over_its_own_outputs() -> None:
    """Every command of `make demo` that writes an --out replaces it (each refuses to without
    --overwrite true), so that a second `make demo` in the same checkout runs through."""
    makefile = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    recipe = makefile.split("\ndemo:", 1)[1].split("\n\n", 1)[0].replace("\\\n", " ")
    commands = [line.strip() for line in recipe.splitlines() if line.strip().startswith("$(CAGE)")]
    writing = [c for c in commands if "--out " in c]
    assert len(writing) >= 4  # data generate, curve, evaluate, reliance
    assert [c for c in writing if "--overwrite true" not in c] == []
