"""The evaluation report: every artifact from a tiny real policy on the fake environment, the schema,
the dumping metrics, atomic output, bad input."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cage.data.actions import matrix_to_rot6d
from cage.evaluation import media
from cage.evaluation.artifacts import read_trajectories, results_csv, trajectories_npz
from cage.evaluation.closed_loop import run_evaluation, select_levels
from cage.evaluation.plots import _angle_from_start, plot_results
from cage.evaluation.positions import positions_document, to_json
from cage.evaluation.records import Trajectory, TrialRecord
from cage.evaluation.report import build_results
from cage.evaluation.rollout import RolloutConfig
from cage.policies import DiffusionPolicy
from tests.test_evaluation_rollout import FakeEnv, FakeSpec, RecordingPolicy
from tests.test_policy_cage import tiny_cage

LEVELS = {"L0": "training scene", "L1_bg": "new background"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory: pytest.TempPathFactory) -> DiffusionPolicy:
    """A tiny CAGE through the real export and load path (LoRA merged for inference)."""
    folder = tmp_path_factory.mktemp("policy") / "tiny"
    tiny_cage().save_pretrained(folder)
    return DiffusionPolicy.from_pretrained(folder)


def test_a_short_evaluation_writes_every_artifact(
    tiny_policy: DiffusionPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(media, "mp4_available", lambda: False)  # GIFs, whatever is installed
    envs: list[FakeEnv] = []

    def make_env(level: str) -> FakeEnv:
        envs.append(FakeEnv(level, image_size=32))
        return envs[-1]

    spec = FakeSpec(max_steps=8)
    results = run_evaluation(tiny_policy, spec, LEVELS, make_env, tmp_path, trials=2, seed=0, video=True)

    # One environment per trial (the trials of a level run in lockstep), every one closed.
    assert [env.level for env in envs] == [level for level in LEVELS.values() for _ in range(2)]
    assert all(env.closed for env in envs)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == results
    assert results["task"] == "transport" and results["stages"] == ["reach", "grasp", "drop"]
    assert results["policy"]["name"] == "CAGE" and results["policy"]["cameras"] == ["fixed", "in_hand"]
    assert results["settings"]["rollout"]["max_steps"] == 8 and results["settings"]["trials"] == 2
    for level in LEVELS:
        rates = results["success_rate"][level]
        assert set(rates) == set(spec.stages) and all(0 <= r <= 1 for r in rates.values())
        summary = results["levels"][level]
        assert summary["trials"] == 2 and summary["level"] == LEVELS[level]
        assert summary["task_info_mean"] == {"block_height": pytest.approx(0.02)}  # booleans are left out
        records = summary["records"]
        assert [r["trial"] for r in records] == [0, 1]
        assert all(r["steps"] == 8 and r["predictions"] == 2 and not r["success"] for r in records)
        # Every level starts from the same positions with the same sampling seeds.
        assert [r["position"] for r in records] == [r["position"] for r in results["levels"]["L0"]["records"]]
        assert [r["seed"] for r in records] == [r["seed"] for r in results["levels"]["L0"]["records"]]
    assert records[0]["seed"] == records[1]["seed"] and results["settings"]["batch_size"] == 2  # one batch
    assert results["timing"]["predictions"] == 8 and results["timing"]["ms_per_prediction"] > 0

    rows = list(csv.DictReader(io.StringIO((tmp_path / "results.csv").read_text())))
    assert [row["level"] for row in rows] == list(LEVELS)
    assert set(rows[0]) >= {"trials", "reach", "grasp", "drop", "completed", "block_height"}
    for name in ("results.png", "positions.png", "trajectories.png", "grasp_attempts.png"):
        assert (tmp_path / name).read_bytes().startswith(PNG_MAGIC), name
    for level in LEVELS:  # every trial's grasp attempt, counted by outcome
        attempts = [r["grasp_attempt"] for r in results["levels"][level]["records"]]
        assert all(len(a["offset"]) == 2 and 0 < a["height"] < 0.5 for a in attempts), attempts
        assert sum(s["trials"] for s in results["levels"][level]["grasp_attempts"].values()) == 2
    assert (tmp_path / "positions.json").read_text() == to_json(positions_document(spec, 2, 0))
    for level in LEVELS:
        video = tmp_path / results["artifacts"]["videos"][level]
        with Image.open(video) as image:
            # Steps 0, 2, 4, 6 and the final observation; both 32-px cameras side by side.
            assert image.n_frames == 5 and image.width == 64
    assert not list(tmp_path.glob(".*.tmp"))

    # Every step of every trial: the pose observed before each command and after the last, the commands
    # exactly as the environment received them.
    assert results["artifacts"]["trajectories"] == "trajectories.npz"
    assert results["artifacts"]["trajectories_plot"] == "trajectories.png"
    assert all("trajectory" not in r for level in LEVELS for r in results["levels"][level]["records"])
    trajectories = read_trajectories(tmp_path)
    assert list(trajectories) == list(LEVELS)
    runs = iter(envs)
    for level in LEVELS:
        assert len(trajectories[level]) == 2
        for trajectory in trajectories[level]:
            env = next(runs)
            assert trajectory.poses.shape == (9, 10) and trajectory.commands.shape == (8, 10)
            np.testing.assert_array_equal(trajectory.commands, np.stack(env.commands))
            np.testing.assert_allclose(trajectory.poses[0, :3], [0.4, 0.0, 0.22])  # FakeEnv's start
            np.testing.assert_array_equal(trajectory.poses[-1], env.pose.astype(np.float32))
            # FakeEnv takes the commanded rotation and width at once: each pose carries its command's.
            np.testing.assert_array_equal(trajectory.poses[1:, 3:], trajectory.commands[:, 3:])


def test_the_trajectory_plot_measures_rotation_from_the_start_pose() -> None:
    def about(axis: int, degrees: float) -> torch.Tensor:
        c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
        i, j = [k for k in range(3) if k != axis]
        rotation = torch.eye(3, dtype=torch.float64)
        rotation[i, i], rotation[i, j], rotation[j, i], rotation[j, j] = c, -s, s, c
        return rotation

    start = about(0, 180.0)  # top-down, as the experts start
    rotations = torch.stack([start, start @ about(2, 30.0), about(1, 90.0) @ start, start @ about(0, 135.0)])
    angles = np.degrees(_angle_from_start(matrix_to_rot6d(rotations).numpy()))
    np.testing.assert_allclose(angles, [0.0, 30.0, 90.0, 135.0], atol=1e-6)


def test_trajectories_of_unequal_length_round_trip_padded_with_nan(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)

    def trajectory(steps: int) -> Trajectory:
        return Trajectory(
            rng.random((steps + 1, 10), dtype=np.float32), rng.random((steps, 10), dtype=np.float32)
        )

    written = {"L0": [trajectory(3), trajectory(5)], "L1_bg": [trajectory(0)]}
    (tmp_path / "trajectories.npz").write_bytes(trajectories_npz(written))
    with np.load(tmp_path / "trajectories.npz") as data:
        assert data["L0/poses"].shape == (2, 6, 10) and data["L0/steps"].tolist() == [3, 5]
        assert np.isnan(data["L0/poses"][0, 4:]).all() and np.isnan(data["L0/commands"][0, 3:]).all()
        assert data["L1_bg/commands"].shape == (1, 0, 10)
    read = read_trajectories(tmp_path / "trajectories.npz")
    assert list(read) == list(written)
    for level, trials in written.items():
        for expected, actual in zip(trials, read[level], strict=True):
            np.testing.assert_array_equal(actual.poses, expected.poses)
            np.testing.assert_array_equal(actual.commands, expected.commands)


def test_trials_run_one_by_one_with_batch_size_one(tmp_path: Path) -> None:
    results = run_evaluation(RecordingPolicy(), FakeSpec(max_steps=4), {"L0": None}, FakeEnv, tmp_path,
                             trials=3, batch_size=1, video=False)  # fmt: skip
    records = results["levels"]["L0"]["records"]
    assert len({r["seed"] for r in records}) == 3 and results["artifacts"]["videos"] == {}
    assert not (tmp_path / "videos").exists()


def test_dumping_counts_balls_over_all_trials_and_over_grasped_ones() -> None:
    def record(trial: int, grasp: bool, pour: bool, balls: int) -> TrialRecord:
        stages = {"grasp": grasp, "pour": pour, "place": False}
        info = {"balls_in_bowl": balls, "balls_total": 10}
        return TrialRecord(trial, seed=trial, position=None, stages=stages, task_info=info, steps=50)

    spec = FakeSpec(name="dumping", stages=("grasp", "pour", "place"), max_steps=50)
    records = {"L0": [record(0, True, True, 9), record(1, True, False, 4), record(2, False, False, 0)],
               "L2": [record(0, False, False, 0), record(1, False, False, 0)]}  # fmt: skip
    results = build_results(spec, records, RolloutConfig(max_steps=50), RecordingPolicy(), 0, 1.0)
    assert results["success_rate"]["L0"] == pytest.approx({"grasp": 2 / 3, "pour": 1 / 3, "place": 0.0})
    l0, l2 = results["levels"]["L0"], results["levels"]["L2"]
    assert l0["successes"] == {"grasp": 2, "pour": 1, "place": 0} and l0["completed"] == 0
    assert l0["task_info_mean"]["balls_in_bowl"] == pytest.approx(13 / 3)  # the paper's "# ball"
    assert l0["task_info_mean_given_grasp"]["balls_in_bowl"] == pytest.approx(6.5)  # "# ball (g)"
    assert l2["task_info_mean_given_grasp"] == {"balls_in_bowl": None, "balls_total": None}
    row = list(csv.DictReader(io.StringIO(results_csv(results))))[0]
    assert float(row["balls_in_bowl_given_grasp"]) == pytest.approx(6.5) and float(
        row["grasp"]
    ) == pytest.approx(2 / 3, abs=1e-4)
    results["policy"]["name"] = "RecordingPolicy"
    assert plot_results(results).startswith(PNG_MAGIC)  # with the task-completion panel


def test_a_failed_evaluation_leaves_the_output_folder_as_it_was(tmp_path: Path) -> None:
    (tmp_path / "results.json").write_text("previous")

    def make_env(level: str) -> FakeEnv:
        if level == "new background":
            raise RuntimeError("renderer crashed")
        return FakeEnv(level)

    with pytest.raises(RuntimeError, match="renderer crashed"):
        run_evaluation(RecordingPolicy(), FakeSpec(max_steps=4), LEVELS, make_env, tmp_path, trials=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    assert (tmp_path / "results.json").read_text() == "previous"


def test_unknown_level_names_and_bad_settings_raise_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"unknown level\(s\) \['L9'\] in levels 'default'.*'L0', 'L1_bg'"):
        select_levels(LEVELS, ["L0", "L9"], source="default")
    assert list(select_levels(LEVELS, ["L1_bg", "L0"], source="default")) == ["L1_bg", "L0"]
    assert list(select_levels(LEVELS, "L1_bg", source="default")) == ["L1_bg"]  # one name, not 5 letters
    with pytest.raises(ValueError, match="trials >= 1"):
        run_evaluation(RecordingPolicy(), FakeSpec(), LEVELS, FakeEnv, tmp_path, trials=0)
    assert not any(tmp_path.iterdir())
