"""`cage data inspect` (cage/data/inspect.py, cage/data/checks.py): planted faults are found where they
were planted, a clean episode is left alone, and the pictures show the windows training serves."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cage.cli import main
from cage.constants import IMAGES
from cage.data.datamodule import DemoDataModule
from cage.data.inspect import _window_views, default_spec, inspect_shards
from cage.data.manifest import resolve_shards
from cage.data.shards import iter_episodes, write_shards
from cage.data.sources.synthetic import synthetic_episodes
from cage.data.windows import DecodedEpisode
from cage.policies.rise_lite import RISELite
from tests.test_policy_baselines import TINY_RISE
from tests.test_policy_cage import tiny_cage

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def faulty_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Five synthetic episodes; 1-4 each carry one planted fault, episode 0 none."""
    episodes = list(synthetic_episodes(5, frames_per_episode=10, image_size=32, seed=3))
    # In view (the middle of the workspace, where the fixed camera looks) and far out of it.
    episodes[0].metadata["init"] = {"objects": {"block": {"xy": [0.525, 0.0], "z": 0.02}}}
    episodes[1].frames["in_hand"][:] = episodes[1].frames["in_hand"][0]  # a frozen camera
    episodes[2].action[:, 9] = 0.04  # a commanded width stuck at one value
    episodes[3].action[5, 0] += 1.0  # one command a metre off
    episodes[4].timestamps[6:] += 0.5  # a gap before frame 6
    episodes[4].metadata["init"] = {"objects": {"block": {"xy": [0.525, 0.9], "z": 0.02}}}
    return write_shards(episodes, tmp_path_factory.mktemp("faulty") / "shards", progress=False)


def test_each_planted_fault_is_found_at_its_episode_and_frame_and_nothing_else(
    faulty_shards, tmp_path
) -> None:
    document = inspect_shards(str(faulty_shards), out=str(tmp_path / "out"), draws=2)
    found = {(p["kind"], p["episode"], p["frame"]) for p in document["problems"]}
    assert found == {
        ("frozen_camera", 1, 0),
        ("stuck_width", 2, 0),
        ("outside_workspace", 3, 5),
        ("timestamp_gap", 4, 6),
        ("object_outside_crop", 4, 0),
    }
    message = next(p["message"] for p in document["problems"] if p["kind"] == "frozen_camera")
    assert "'in_hand'" in message
    summary = document["summary"]
    assert summary["episodes"] == 5 and summary["frames"] == 50 and summary["fps"] == 10.0
    # The data's own normalization fills [-1, 1] and cuts nothing.
    assert summary["normalized"]["action"]["x"]["clipped"] == 0.0
    assert max(abs(summary["normalized"]["action"]["x"][k]) for k in ("min", "max")) == pytest.approx(1.0)
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["actions-episode-0.png", "actions-episode-1.png", "inputs-episode-0.png",
                     "inputs-episode-1.png", "inspect.json"]  # fmt: skip
    assert all((tmp_path / "out" / n).read_bytes().startswith(PNG) for n in names if n.endswith(".png"))
    assert json.loads((tmp_path / "out" / "inspect.json").read_text())["problems"] == document["problems"]


def test_the_drawn_augmentations_are_the_ones_training_serves(synthetic_shards) -> None:
    spec = default_spec(resolve_shards(synthetic_shards).manifest, 2, 4, None, None)
    data = DemoDataModule(str(synthetic_shards), spec=spec, val_episodes=0, num_workers=0)
    data.setup("fit")
    stream = data.train_set
    _, episode = next(iter_episodes(stream.shard_set, keys=["ep000002"]))
    decoded = DecodedEpisode.from_episode(2, episode, spec, 1000.0)
    views = _window_views(stream, decoded, 5, draws=3)
    for epoch in range(3):
        stream.set_epoch(epoch)
        served = stream._sample(decoded, 5)[IMAGES]
        for camera, images in served.items():
            assert torch.equal(views[camera][epoch + 1], images), (camera, epoch)
    assert not torch.equal(views["fixed"][1], views["fixed"][2])  # the draws differ


def test_a_policy_brings_its_spec_and_normalization(synthetic_shards, tmp_path, capsys) -> None:
    policy = tiny_cage(obs_horizon=3)
    # A normalization made for moves ten times shorter than this data's: most targets leave [-1, 1].
    policy.action_codec.set_bounds([0.2, -0.4, 0.0], [0.9, 0.4, 0.5], 0.1, reach=0.01)
    policy.save_pretrained(tmp_path / "policy")
    code = main(["data", "inspect", "--shards", str(synthetic_shards), "--policy", str(tmp_path / "policy"),
                 "--out", str(tmp_path / "out"), "--episodes", "[3]", "--draws", "1"])  # fmt: skip
    assert code == 0
    document = json.loads((tmp_path / "out" / "inspect.json").read_text())
    settings = document["settings"]
    assert settings["normalization_from"] == "policy" and settings["normalization"]["reach"] == pytest.approx(
        [0.01] * 3
    )
    assert settings["spec"]["obs_horizon"] == 3 and settings["spec"]["image_size"] == 28
    assert document["summary"]["normalized"]["action"]["x"]["clipped"] > 0.5
    assert sorted(p.name for p in (tmp_path / "out").glob("*.png")) == [
        "actions-episode-3.png",
        "inputs-episode-3.png",
    ]
    printed = capsys.readouterr().out
    assert "normalization: policy's, relative" in printed and "problems: none found" in printed


def test_a_camera_frame_policy_checks_commands_in_its_frame(synthetic_shards, tmp_path) -> None:
    """RISE-lite is served poses in the fixed camera's frame and its box is in that frame: the commands are
    checked there (in the robot frame every one of them was outside the camera-frame box)."""
    policy = RISELite(**TINY_RISE)
    data = DemoDataModule(str(synthetic_shards), spec=policy.data_spec, val_episodes=0, num_workers=0)
    data.setup("fit")
    codec = data.action_codec
    policy.action_codec.set_bounds(
        codec.workspace_low.tolist(),
        codec.workspace_high.tolist(),
        float(codec.width_max),
        codec.reach.tolist(),
    )
    policy.save_pretrained(tmp_path / "policy")
    document = inspect_shards(
        str(synthetic_shards),
        policy=str(tmp_path / "policy"),
        out=str(tmp_path / "out"),
        episodes=[0],
        draws=1,
    )
    assert document["problems"] == []
    assert document["settings"]["workspace_box"]["from"] == "the policy's, in the fixed camera's frame"


def test_bad_requests_are_one_clear_error(synthetic_shards, tmp_path, capsys) -> None:
    assert main(["data", "inspect", "--shards", str(synthetic_shards), "--episodes", "[7]",
                 "--out", str(tmp_path / "out")]) == 2  # fmt: skip
    error = capsys.readouterr().err
    assert "episodes [7] are not in" in error and "manifest.json" in error
    assert not (tmp_path / "out").exists()  # nothing written
    with pytest.raises(ValueError, match="frame 40 is outside episode 0's 12 frames"):
        inspect_shards(str(synthetic_shards), episodes=[0], frame=40, out=str(tmp_path / "out2"))
    assert not (tmp_path / "out2").exists()
