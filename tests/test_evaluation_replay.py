"""Open-loop replay (cage/evaluation/replay.py): the observations a robot would have sent, the chunks it
was shown, and the errors against them."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cage import constants as K
from cage.cli import main
from cage.data.sources.synthetic import synthetic_episodes
from cage.data.spec import DataSpec
from cage.evaluation.replay import blindness, recorded_observations, replay_episode, replay_episodes
from tests.test_policy_cage import tiny_cage

SPEC = DataSpec(("fixed", "in_hand"), obs_horizon=2, action_horizon=5, image_size=28, resize_size=32)


@pytest.fixture(scope="module")
def episode():
    return next(synthetic_episodes(1, frames_per_episode=9, image_size=32, seed=4))


def test_every_frame_sees_its_history_and_the_actions_from_it_on(episode) -> None:
    obs, demonstrated = recorded_observations(episode, SPEC)
    assert obs[K.IMAGES]["fixed"].shape == (9, 2, 32, 32, 3) and demonstrated.shape == (9, 5, 10)
    for t in (0, 4, 8):
        history = [max(t - 1, 0), t]  # the first frame repeats before the start
        assert np.array_equal(obs[K.IMAGES]["in_hand"][t].numpy(), episode.frames["in_hand"][history])
        assert np.array_equal(obs[K.PROPRIO][t].numpy(), episode.proprio[history])
        chunk = [min(t + i, 8) for i in range(5)]  # the last action repeats past the end
        assert np.array_equal(demonstrated[t], episode.action[chunk])


def test_depth_cameras_get_metres_and_calibration(episode) -> None:
    spec = DataSpec(("fixed",), obs_horizon=1, action_horizon=3, image_size=32, resize_size=32,
                    depth_cameras=("fixed",), proprio=False)  # fmt: skip
    obs, _ = recorded_observations(episode, spec, depth_scale=1000.0)
    assert obs[K.DEPTH]["fixed"].shape == (9, 1, 32, 32)
    assert torch.allclose(
        obs[K.DEPTH]["fixed"][3, 0], torch.from_numpy(episode.depth["fixed"][3] / 1000.0).float()
    )
    assert obs[K.INTRINSICS]["fixed"].shape == (9, 3, 3) and obs[K.EXTRINSICS]["fixed"].shape == (9, 4, 4)


def test_a_policy_that_holds_still_scores_the_hold_error_and_an_oracle_zero(episode) -> None:
    def double(answer):
        return SimpleNamespace(data_spec=SPEC, action_horizon=5, device="cpu", predict_action=answer)

    holding = replay_episode(double(lambda obs, noise: obs[K.PROPRIO][:, -1:].repeat(1, 5, 1)), episode)
    assert holding.xyz_error == pytest.approx(holding.hold_error) and holding.hold_error > 0.01
    _, demonstrated = recorded_observations(episode, SPEC)
    calls = iter(np.split(demonstrated, [4, 8]))  # batches of 4, 4 and 1 frames
    oracle = replay_episode(double(lambda obs, noise: torch.from_numpy(next(calls))), episode, batch_size=4)
    assert oracle.xyz_error == 0.0


def test_cameras_the_recording_lacks_are_named(episode) -> None:
    spec = DataSpec(("fixed", "wrist"), obs_horizon=2, action_horizon=5, image_size=28, resize_size=32)
    with pytest.raises(KeyError, match=r"cameras \['wrist'\]"):
        recorded_observations(episode, spec)


def test_a_policy_that_ignores_its_images_is_flagged_blind_and_one_that_reads_them_is_not() -> None:
    episodes = list(synthetic_episodes(3, frames_per_episode=6, image_size=32, seed=9))
    reference = torch.from_numpy(episodes[0].frames["fixed"][0]).float()

    def policy(reads_images: bool) -> SimpleNamespace:
        def predict_action(obs, noise):
            chunk = obs[K.PROPRIO][:, -1:].repeat(1, 5, 1) + 0.01 * noise
            if reads_images:  # how far the newest fixed-camera frame is from one reference frame
                seen = (obs[K.IMAGES]["fixed"][:, -1].float() - reference).abs().mean(dim=(1, 2, 3))
                chunk[..., 0] += seen[:, None] / 25.5
            return chunk

        return SimpleNamespace(data_spec=SPEC, action_horizon=5, device="cpu", predict_action=predict_action)

    rows, replays = replay_episodes(policy(reads_images=False), episodes, [4, 7, 9])
    assert [r["images_from"] for r in rows] == [7, 9, 4] and len(replays) == 3
    assert all(r["image_sensitivity_m"] == 0.0 for r in rows)  # same noise, same poses: the same chunks
    verdict = blindness(rows)
    assert verdict["blind"] is True and "another episode's images" in verdict["rule"]
    rows, _ = replay_episodes(policy(reads_images=True), episodes, [4, 7, 9])
    assert blindness(rows)["blind"] is False
    single, _ = replay_episodes(policy(reads_images=True), episodes[:1], [4])
    assert "image_sensitivity_m" not in single[0] and blindness(single)["blind"] is None


def test_cage_replay_writes_its_report_and_a_plot_per_episode(
    synthetic_shards: Path, tmp_path: Path, capsys
) -> None:
    folder = tmp_path / "policy"
    tiny_cage().save_pretrained(folder)
    out = tmp_path / "replay"
    argv = ["replay", "--policy", str(folder), "--shards", str(synthetic_shards), "--episodes", "[1, 3]"]
    assert main([*argv, "--out", str(out)]) == 0
    document = json.loads((out / "replay.json").read_text())
    assert [r["index"] for r in document["episodes"]] == [1, 3] and document["blind"]["blind"] is not None
    assert all(r["frames"] == 12 and r["hold_error_m"] > 0 for r in document["episodes"])
    assert sorted(p.name for p in out.iterdir()) == ["episode-1.png", "episode-3.png", "replay.json"]
    printed = capsys.readouterr().out
    assert "open-loop replay" in printed and "blindness check" in printed
    assert main([*argv[:-1], "[1, 99]"]) == 2  # an episode the set does not have
    assert "no episodes [99]" in capsys.readouterr().err
    # A replay is replaced only when asked, and then whole: the other episodes' plots go with it.
    again = [*argv[:-1], "[2]", "--out", str(out)]
    assert main(again) == 2 and "already holds a replay" in capsys.readouterr().err
    assert json.loads((out / "replay.json").read_text()) == document
    assert main([*again, "--overwrite", "true"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["episode-2.png", "replay.json"]
