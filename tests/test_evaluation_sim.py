"""`evaluate` and `cage evaluate` against the real simulator."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from cage.cli import main
from cage.constants import SIMULATOR_REVISION
from cage.evaluation import evaluate, evaluate_policy, generate_positions, read_trajectories
from cage.evaluation.positions import load_positions, recorded_positions_document, to_json
from cage.sim import load_levels, task_spec
from cage.sim.scene import HOME_POSITION
from tests.test_policy_cage import tiny_cage


@pytest.fixture(scope="module")
def policy_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny CAGE (28-px crops of 32-px frames, so the simulator renders at 32 px)."""
    folder = tmp_path_factory.mktemp("policy") / "tiny"
    tiny_cage().save_pretrained(folder)
    return folder


def test_evaluate_in_the_simulator_writes_every_artifact(policy_folder: Path, tmp_path: Path) -> None:
    levels = list(load_levels("default"))[:2]
    results = evaluate(policy_folder, "transport", trials=2, out=tmp_path, max_steps=6, level_names=levels)
    assert json.loads((tmp_path / "results.json").read_text()) == results
    assert list(results["success_rate"]) == levels
    assert results["stages"] == list(task_spec("transport").stages)
    assert results["settings"]["image_size"] == 32 and results["settings"]["levels_file"] == "default"
    assert results["settings"]["simulator_revision"] == SIMULATOR_REVISION  # which physics made the numbers
    assert results["settings"]["software"]["mujoco"] == mujoco.__version__  # and which MuJoCo ran it
    for level in levels:
        records = results["levels"][level]["records"]
        assert len(records) == 2 and all(r["steps"] <= 6 for r in records)
        assert set(records[0]["stages"]) == set(results["stages"])
        assert (tmp_path / results["artifacts"]["videos"][level]).stat().st_size > 0
    for name in (
        "results.csv",
        "results.png",
        "positions.json",
        "positions.png",
        "trajectories.npz",
        "trajectories.png",
        "grasp_attempts.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    trajectories = read_trajectories(tmp_path)
    for level in levels:  # from the simulator's home pose, one command per step
        for record, trajectory in zip(results["levels"][level]["records"], trajectories[level], strict=True):
            assert trajectory.commands.shape == (record["steps"], 10)
            np.testing.assert_allclose(trajectory.poses[0, :3], HOME_POSITION, atol=1e-3)
    # The expert's paths from the same positions, in full (not cut at max_steps): it closes on the block.
    assert results["artifacts"]["expert_trajectories"] == "expert_trajectories.npz"
    experts = read_trajectories(tmp_path / "expert_trajectories.npz")
    positions = json.loads((tmp_path / "positions.json").read_text())["positions"]
    for level in levels:
        for expert, position in zip(experts[level], positions, strict=True):
            np.testing.assert_allclose(expert.poses[0, :3], HOME_POSITION, atol=1e-3)
            closed = int(np.argmax(expert.commands[:, 9] < 0.01))
            assert closed > 6 and len(expert.commands) > closed
            block = np.asarray(position["objects"]["block"]["xy"])
            assert np.linalg.norm(expert.poses[closed, :2] - block) < 0.015
    np.testing.assert_allclose(experts[levels[0]][0].poses, experts[levels[1]][0].poses)  # a background

    # The report is not replaced unless asked for (checked before the policy loads); replaced, the
    # earlier report's videos of levels not run again go with it.
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    with pytest.raises(FileExistsError, match=r"already holds an evaluation report.*--overwrite true"):
        evaluate(policy_folder, "transport", trials=1, out=tmp_path, max_steps=2, level_names=levels[1:])
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    again = evaluate(policy_folder, "transport", trials=1, out=tmp_path, max_steps=2, level_names=levels[1:],
                     overwrite=True)  # fmt: skip
    assert sorted(p.relative_to(tmp_path).as_posix() for p in (tmp_path / "videos").iterdir()) == [
        again["artifacts"]["videos"][levels[1]]
    ]


def test_cli_runs_an_evaluation(policy_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    level = next(iter(load_levels("default")))
    assert main(["evaluate", "--ckpt", str(policy_folder), "--task", "transport", "--trials", "1",
                 "--max_steps", "4", "--level_names", level, "--video", "false",
                 "--precision", "bf16-mixed", "--ensemble_horizon", "16", "--ensemble_k", "-0.04",
                 "--out", str(tmp_path)]) == 0  # fmt: skip
    results = json.loads((tmp_path / "results.json").read_text())
    assert list(results["levels"]) == [level] and not (tmp_path / "videos").exists()
    assert results["settings"]["precision"] == "bf16-mixed"
    rollout = results["settings"]["rollout"]
    assert rollout["ensemble_horizon"] == 16 and rollout["ensemble_k"] == [-0.04] * 3  # RISE's protocol
    assert level in capsys.readouterr().out  # the summary table


def test_bad_task_or_level_is_one_clear_error_before_anything_runs(
    policy_folder: Path, tmp_path: Path
) -> None:
    with pytest.raises(ValueError, match="unknown task 'chopping'.*transport"):
        evaluate(policy_folder, "chopping", out=tmp_path)
    with pytest.raises(ValueError, match=r"unknown level\(s\) \['L9'\]"):
        evaluate(policy_folder, "transport", level_names=["L9"], out=tmp_path)
    with pytest.raises((ValueError, FileNotFoundError), match="no_such_levels"):
        evaluate(policy_folder, "transport", levels="no_such_levels", out=tmp_path)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("task", ["transport", "dumping"])
def test_every_task_has_feasible_evaluation_positions(task: str) -> None:
    spec = task_spec(task)
    positions = generate_positions(spec, 15, seed=0)
    assert all(set(p["objects"]) == set(spec.objects) for p in positions)


def test_cli_help_lists_the_evaluation_options(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in ("--ckpt", "--task", "--levels", "--trials", "--out", "--inference_interval", "--video"):
        assert option in text, option


def test_a_simulator_without_the_contract_api_is_one_clear_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    try:
        import cage.sim
    except ImportError:  # no simulator at all: the same error, from the import
        pass
    else:
        monkeypatch.delattr(cage.sim, "TabletopEnv", raising=False)
    with pytest.raises(ImportError, match=r"cage\.sim"):
        evaluate(tmp_path / "policy", "transport", out=tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["DP", "RISELite"])
def test_the_baselines_run_in_the_simulator(name: str, tmp_path: Path) -> None:
    """DP (RGB, T_o = 2) and RISE-lite (RGB-D point cloud, camera-frame actions) through one short trial."""
    from cage.policies import DP, RISELite
    from tests.test_policy_baselines import TINY_DP, TINY_RISE

    policy = DP(**TINY_DP) if name == "DP" else RISELite(**TINY_RISE)
    policy.save_pretrained(tmp_path / name)
    results = evaluate(tmp_path / name, "transport", trials=1, max_steps=5, level_names=["L0"],
                       video=False, out=tmp_path / "out")  # fmt: skip
    record = results["levels"]["L0"]["records"][0]
    assert results["policy"]["class"].endswith(name) and record["steps"] == 5 and record["predictions"] == 2


def test_evaluation_starts_from_a_positions_file(policy_folder: Path, tmp_path: Path) -> None:
    """`--positions FILE`: the trials start at the file's first layouts, not at the seeded ones."""
    spec = task_spec("transport")
    seeded = generate_positions(spec, 3, seed=7)
    document = recorded_positions_document(spec, seeded, source={"test": "seed 7"})
    path = tmp_path / "starts.json"
    path.write_text(to_json(document))
    results = evaluate(policy_folder, "transport", trials=2, out=tmp_path / "out", max_steps=2,
                       level_names=["L0"], video=False, positions=path)  # fmt: skip
    used = [r["position"] for r in results["levels"]["L0"]["records"]]
    assert used == seeded[:2] and used != generate_positions(spec, 2, seed=0)
    written = load_positions(tmp_path / "out" / "positions.json")
    assert written["positions"] == seeded[:2] and written["source"] == {"test": "seed 7"}
    assert results["settings"]["positions_file"] == str(path)


def test_a_positions_file_that_does_not_fit_is_one_clear_error(policy_folder: Path, tmp_path: Path) -> None:
    for name, task, n in (("short", "transport", 2), ("dumping", "dumping", 3)):
        spec = task_spec(task)
        document = recorded_positions_document(spec, generate_positions(spec, n), source={})
        (tmp_path / f"{name}.json").write_text(to_json(document))
    (tmp_path / "broken.json").write_text("{not json")
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"short\.json: field 'positions' holds 2 layouts, 3 trials"):
        evaluate(policy_folder, "transport", trials=3, out=out, positions=tmp_path / "short.json")
    with pytest.raises(ValueError, match=r"dumping\.json: field 'task' is 'dumping'"):
        evaluate(policy_folder, "transport", trials=2, out=out, positions=tmp_path / "dumping.json")
    with pytest.raises(ValueError, match=r"broken\.json: unreadable"):
        evaluate(policy_folder, "transport", trials=2, out=out, positions=tmp_path / "broken.json")
    assert not out.exists()


def test_a_policy_in_memory_is_evaluated_at_the_precision_asked_and_left_as_it_was(tmp_path: Path) -> None:
    """`evaluate_policy` (`ClosedLoopSuccess`'s): bf16 for the rollouts, the policy's own precision, its
    weights (no bf16 copies kept) and its training mode after."""
    policy = tiny_cage().train()
    before = {name: p.clone() for name, p in policy.state_dict().items()}
    results = evaluate_policy(policy, "transport", tmp_path, level_names="L0", trials=1, max_steps=3,
                              video=False, precision="bf16-mixed")  # fmt: skip
    assert results["settings"]["precision"] == "bf16-mixed"
    assert results["levels"]["L0"]["records"][0]["steps"] == 3
    assert policy.training and policy.inference_precision == "32-true" and policy.bf16_weights is None
    after = policy.state_dict()
    assert all(after[name].dtype == p.dtype and torch.equal(after[name], p) for name, p in before.items())
    default = evaluate_policy(policy, "transport", tmp_path / "own", level_names="L0", trials=1, max_steps=3,
                              video=False)  # fmt: skip
    assert default["settings"]["precision"] == "32-true"
    policy.set_inference_precision("bf16-mixed")
    copies = policy.bf16_weights
    evaluate_policy(policy, "transport", tmp_path / "bf16", level_names="L0", trials=1, max_steps=3,
                    video=False, precision="bf16-mixed")  # fmt: skip
    assert policy.bf16_weights is copies  # already at the precision asked: its copies kept, not made again
