"""DP and RISE-lite through `cage fit` on the shared synthetic shards, and RISE-lite without depth."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from cage.cli import main
from cage.data.shards import ShardError, write_shards
from cage.data.sources.synthetic import synthetic_episodes
from tests.conftest import ROOT, TRANSPORT

METHODS = ROOT / "experiments" / "methods"
TINY = {
    "dp": ROOT / "tests" / "configs" / "tiny_dp.yaml",
    "rise_lite": ROOT / "tests" / "configs" / "tiny_rise_lite.yaml",
}


def fit_args(method: str, shards: Path, root: Path) -> list[str]:
    return [
        "fit",
        "--config", TRANSPORT,
        "--config", str(METHODS / f"{method}.yaml"),
        "--config", str(TINY[method]),
        "--data.shards", str(shards),
        "--trainer.fast_dev_run", "true",
        "--trainer.default_root_dir", str(root),
    ]  # fmt: skip


@pytest.mark.parametrize("method", list(TINY))
def test_fast_dev_run_through_cli(method: str, synthetic_shards: Path, tmp_path: Path) -> None:
    """One training and one validation batch (sampling and the robot-frame errors included)."""
    assert main(fit_args(method, synthetic_shards, tmp_path)) == 0


def test_rise_lite_on_shards_without_depth_is_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    episodes = synthetic_episodes(2, frames_per_episode=4, image_size=32, seed=1)
    shards = tmp_path / "rgb_only"
    write_shards((dataclasses.replace(e, depth={}) for e in episodes), shards, progress=False)
    assert main(fit_args("rise_lite", shards, tmp_path / "runs")) == 2
    err = capsys.readouterr().err
    assert "manifest.json: camera 'fixed' has no depth with intrinsics" in err and "Traceback" not in err
    with pytest.raises(ShardError, match=r"manifest\.json: camera 'fixed' has no depth"):
        main([*fit_args("rise_lite", shards, tmp_path / "runs"), "--debug"])  # the traceback, on request
