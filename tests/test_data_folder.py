"""`cage data convert folder` (cage/data/sources/folder.py): the plain layout, written by the README's
example, round-trips into shards; broken episodes are dropped with the file named, nothing else lost."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cage.cli import main
from cage.data.manifest import resolve_shards
from cage.data.shards import iter_episodes
from cage.data.sources.folder import convert_folder
from cage.data.sources.report import REPORT_NAME
from cage.data.sources.synthetic import synthetic_episodes


def write_episode(folder, frames, proprio, action, timestamps=None, cameras=None):
    """The README's example: one episode of the plain layout, from numpy arrays a rig's logger holds."""
    folder = Path(folder)
    for camera, images in frames.items():  # camera -> uint8 (T, H, W, 3)
        (folder / camera).mkdir(parents=True, exist_ok=True)
        for index, image in enumerate(images):
            Image.fromarray(image).save(folder / camera / f"{index:06d}.png")
    np.save(folder / "proprio.npy", proprio)  # (T, 10): xyz m, rot6d, width m
    np.save(folder / "action.npy", action)
    if timestamps is not None:
        np.save(folder / "timestamps.npy", timestamps)  # (T,) seconds
    if cameras is not None:  # {"fixed": {"intrinsics": K, "extrinsics": camera-to-base}}
        (folder / "cameras.json").write_text(json.dumps(cameras))


@pytest.fixture(scope="module")
def source() -> list:
    return list(synthetic_episodes(4, frames_per_episode=6, image_size=24, seed=5))


def tree(root: Path, episodes: list) -> Path:
    for i, episode in enumerate(episodes):
        calibration = {c: {"intrinsics": episode.intrinsics[c].tolist()} for c in episode.intrinsics}
        for camera, pose in episode.extrinsics.items():
            calibration[camera]["extrinsics"] = pose.tolist()
        write_episode(root / f"episode_{i:03d}", episode.frames, episode.proprio, episode.action,
                      episode.timestamps if i != 1 else None, calibration)  # fmt: skip
    return root


def test_episodes_round_trip_and_broken_ones_are_dropped_with_the_file_named(source, tmp_path) -> None:
    root = tree(tmp_path / "rig", source)
    (root / "episode_002" / "in_hand" / "000003.png").write_bytes(b"not a png")  # a corrupt frame
    np.save(root / "episode_003" / "action.npy", source[3].action[:, :7])  # the wrong shape
    manifest = convert_folder(str(root), str(tmp_path / "shards"))
    shard_set = resolve_shards(Path(manifest).parent)
    decoded = [episode for _, episode in iter_episodes(shard_set)]
    assert len(decoded) == 2 and shard_set.manifest["fps"] == 10.0
    for episode, original in zip(decoded, source[:2], strict=True):
        assert np.array_equal(episode.proprio, original.proprio) and np.array_equal(
            episode.action, original.action
        )
        assert np.allclose(episode.timestamps, original.timestamps)  # episode 1's come from fps
        assert np.allclose(episode.extrinsics["fixed"], original.extrinsics["fixed"])
        for camera in ("fixed", "in_hand"):  # PNG in, JPEG (quality 95) in the shards
            difference = np.abs(episode.frames[camera].astype(int) - original.frames[camera]).mean()
            assert difference < 8.0, camera  # of 255; another frame differs by tens
    assert decoded[1].metadata["folder"] == "episode_001"
    report = json.loads((shard_set.manifest_path.parent / REPORT_NAME).read_text())
    assert [e["folder"] for e in report["episodes"]] == ["episode_000", "episode_001"]
    reasons = {d["folder"]: d["reason"] for d in report["dropped"]}
    assert "000003.png: cannot decode" in reasons["episode_002"]
    assert "action.npy: shape (6, 7), expected (6, 10)" in reasons["episode_003"]


def test_more_broken_episodes_are_dropped_with_the_file_named(source, tmp_path) -> None:
    root = tree(tmp_path / "rig", [source[0]] * 5)
    empty = root / "episode_001"  # no poses and no frames
    for path in sorted(empty.rglob("*.png")):
        path.unlink()
    for name in ("proprio.npy", "action.npy"):
        np.save(empty / name, np.zeros((0, 10), np.float32))
    calibration = json.loads((root / "episode_002" / "cameras.json").read_text())
    calibration["fixed"]["intrinsics"][2] = [0.0, 1.0]  # a row cut short
    (root / "episode_002" / "cameras.json").write_text(json.dumps(calibration))
    calibration = json.loads((root / "episode_003" / "cameras.json").read_text())
    calibration["fixed"]["extrinsics"][2] = [-v for v in calibration["fixed"]["extrinsics"][2]]  # z flipped
    (root / "episode_003" / "cameras.json").write_text(json.dumps(calibration))
    frame = root / "episode_004" / "fixed" / "000005.png"
    frame.rename(frame.with_name("\u00b2.png"))  # a digit to str.isdigit, not to int()
    manifest = convert_folder(str(root), str(tmp_path / "shards"))
    report = json.loads((Path(manifest).parent / REPORT_NAME).read_text())
    assert [e["folder"] for e in report["episodes"]] == ["episode_000"]
    reasons = {d["folder"]: d["reason"] for d in report["dropped"]}
    assert "episode_001/proprio.npy: no poses" in reasons["episode_001"]
    assert "episode_002/cameras.json: fixed.intrinsics must be 3 rows of 3 numbers" in reasons["episode_002"]
    assert "Episode.extrinsics['fixed']: the rotation (3x3 block) is a reflection" in reasons["episode_003"]
    assert "\u00b2.png: frame files are named by their index" in reasons["episode_004"]


def test_an_episode_calibrated_unlike_the_first_kept_is_dropped_naming_it(source, tmp_path) -> None:
    """One folder without cameras.json among calibrated ones: dropped with its folder and the difference,
    not a failure of the whole conversion in write_shards that names neither folder."""
    root = tree(tmp_path / "rig", source[:3])
    np.save(root / "episode_000" / "action.npy", source[0].action[:, :9])  # dropped: not the first kept
    (root / "episode_002" / "cameras.json").unlink()
    manifest = convert_folder(str(root), str(tmp_path / "shards"))
    report = json.loads((Path(manifest).parent / REPORT_NAME).read_text())
    assert [e["folder"] for e in report["episodes"]] == ["episode_001"]
    reasons = {d["folder"]: d["reason"] for d in report["dropped"]}
    assert reasons["episode_002"].startswith(
        f"{root / 'episode_002'}: cameras differ from the first kept episode's (episode_001): "
        "fixed.intrinsics is False, not True; fixed.extrinsics is False, not True"
    )
    np.save(root / "episode_000" / "action.npy", source[0].action)
    with pytest.raises(ValueError, match=r"episode_002: cameras differ .* \(episode_000\)"):  # strict
        convert_folder(str(root), str(tmp_path / "strict"), strict=True)
    assert not (tmp_path / "strict").exists()


def test_strict_stops_at_the_first_broken_episode_and_writes_nothing(source, tmp_path, capsys) -> None:
    root = tree(tmp_path / "rig", source[:2])
    (root / "episode_001" / "fixed" / "000002.png").unlink()
    code = main(["data", "convert", "folder", "--root", str(root), "--out", str(tmp_path / "shards"),
                 "--strict", "true"])  # fmt: skip
    assert code == 2
    assert "episode_001/fixed: 5 frames for 6 poses; frame 2 missing" in capsys.readouterr().err
    assert not (tmp_path / "shards").exists()


def test_a_root_without_episodes_is_one_clear_error(tmp_path, capsys) -> None:
    (tmp_path / "empty" / "notes").mkdir(parents=True)
    assert (
        main(["data", "convert", "folder", "--root", str(tmp_path / "empty"), "--out", str(tmp_path / "s")])
        == 2
    )
    assert "no episode folders (folders holding proprio.npy)" in capsys.readouterr().err
