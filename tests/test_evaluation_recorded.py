"""Closed-loop frames as the training data recorded them: the recorded size and the shards' JPEG codec."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cage.constants import IMAGES
from cage.data.frame_codec import jpeg_round_trip
from cage.data.shards import iter_episodes, resolve_shards, write_shards
from cage.data.sources.synthetic import synthetic_episodes
from cage.evaluation import evaluate
from cage.evaluation.recorded import RecordedFrames, recorded_image_size
from tests.test_policy_cage import tiny_cage


def test_jpeg_round_trip_gives_the_frames_a_shard_holds(tmp_path: Path) -> None:
    episode = next(synthetic_episodes(1, frames_per_episode=3, image_size=40))
    write_shards([episode], tmp_path / "shards", jpeg_quality=70)
    ((_, decoded),) = iter_episodes(resolve_shards(str(tmp_path / "shards")))
    for camera, frames in episode.frames.items():
        for t, frame in enumerate(frames):
            np.testing.assert_array_equal(jpeg_round_trip(frame, 70), decoded.frames[camera][t])
    assert not np.array_equal(jpeg_round_trip(frames[0], 70), frames[0])  # the codec does change pixels


class Recorder:
    """The two calls of the env contract that return observations, and one attribute passed through."""

    success = False

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.frame = rng.integers(0, 255, (24, 24, 3), dtype=np.uint8)

    def reset(self, init=None) -> dict:
        return {IMAGES: {"fixed": self.frame}, "proprio": np.zeros(10)}

    def step(self, action) -> dict:
        return self.reset()


def test_recorded_frames_codes_every_observation_and_passes_the_rest_through() -> None:
    env = Recorder()
    wrapped = RecordedFrames(env, quality=80)
    for obs in (wrapped.reset(), wrapped.step(np.zeros(10))):
        np.testing.assert_array_equal(obs[IMAGES]["fixed"], jpeg_round_trip(env.frame, 80))
        assert obs["proprio"] is not None
    assert wrapped.success is False
    with pytest.raises(ValueError, match="quality"):
        RecordedFrames(env, quality=0)


def test_recorded_image_size_is_the_manifests_square_side_or_none() -> None:
    square = {"cameras": {"fixed": {"height": 128, "width": 128}, "in_hand": {"height": 128, "width": 128}}}
    assert recorded_image_size(square, ["fixed", "in_hand"]) == 128
    assert recorded_image_size(None, ["fixed"]) is None
    assert recorded_image_size(square, ["fixed", "wrist"]) is None  # a camera the data lacks
    mixed = {"cameras": {"fixed": {"height": 128, "width": 128}, "in_hand": {"height": 96, "width": 96}}}
    assert recorded_image_size(mixed, ["fixed", "in_hand"]) is None
    assert recorded_image_size({"cameras": {"fixed": {"height": 96, "width": 128}}}, ["fixed"]) is None


def test_evaluate_renders_at_the_recorded_size_through_the_recorded_codec(tmp_path: Path) -> None:
    policy = tiny_cage()
    policy.data_manifest = {
        "jpeg_quality": 90,
        "cameras": {c: {"height": 48, "width": 48} for c in policy.cameras},
    }
    policy.save_pretrained(tmp_path / "policy")
    results = evaluate(tmp_path / "policy", "transport", trials=1, out=tmp_path / "eval", max_steps=2,
                       level_names="L0", video=False)  # fmt: skip
    assert results["settings"]["image_size"] == 48 and results["settings"]["jpeg_quality"] == 90
    bare = evaluate(tmp_path / "policy", "transport", trials=1, out=tmp_path / "eval2", max_steps=2,
                    level_names="L0", video=False, image_size=40)  # fmt: skip
    assert bare["settings"]["image_size"] == 40
    assert json.loads((tmp_path / "eval" / "results.json").read_text())["settings"]["jpeg_quality"] == 90
