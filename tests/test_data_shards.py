"""Episode schema, shard writer, manifest and reader (cage/data/{episode,shards,manifest,shard_reader}.py)."""

import dataclasses
import io
import json
import shutil
import tarfile

import numpy as np
import pytest
from PIL import Image

from cage.data.frame_codec import decode_jpeg
from cage.data.shards import (
    ShardError,
    iter_episodes,
    load_manifest,
    resolve_shards,
    verify_shards,
    write_shards,
)
from cage.data.sources.synthetic import synthetic_episodes, write_synthetic

NUM_EPISODES, NUM_FRAMES, SIZE = 3, 6, 32


@pytest.fixture(scope="module")
def episodes():
    return list(synthetic_episodes(NUM_EPISODES, frames_per_episode=NUM_FRAMES, image_size=SIZE, seed=7))


@pytest.fixture(scope="module")
def shard_dir(episodes, tmp_path_factory):
    out = tmp_path_factory.mktemp("shards") / "set"
    write_shards(episodes, out, episodes_per_shard=2, fps=10.0, progress=False)
    return out


@pytest.fixture
def copy_of_set(shard_dir, tmp_path):
    """A private copy of the shard set for tests that damage it."""
    return shutil.copytree(shard_dir, tmp_path / "set")


def rewrite_member(tar_path, suffix, transform):
    """Rewrite one member of a tar file (the ones whose name ends with `suffix`)."""
    with tarfile.open(tar_path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(tar_path, "w") as tar:
        for member, data in members:
            if member.name.endswith(suffix):
                data = transform(data)
                member.size = len(data)
            tar.addfile(member, io.BytesIO(data))


def test_round_trip_loses_nothing(episodes, shard_dir):
    shard_set = resolve_shards(shard_dir)
    manifest = shard_set.manifest
    assert [s.name for s in shard_set.shards] == ["shard-000000.tar", "shard-000001.tar"]
    assert (manifest["num_episodes"], manifest["num_frames"], manifest["fps"]) == (3, 18, 10.0)
    assert [(e["index"], e["shard"], e["num_frames"]) for e in manifest["episodes"]] == [
        (0, "shard-000000.tar", 6),
        (1, "shard-000000.tar", 6),
        (2, "shard-000001.tar", 6),
    ]
    assert manifest["cameras"]["fixed"] == {
        "height": SIZE,
        "width": SIZE,
        "depth": True,
        "depth_size": [SIZE, SIZE],
        "intrinsics": True,
        "extrinsics": True,
        "camera_to_base": episodes[0].extrinsics["fixed"].tolist(),  # the same in every episode
    }
    assert manifest["cameras"]["in_hand"]["depth"] is False
    assert manifest["cameras"]["in_hand"]["camera_to_base"] is None
    actions = np.concatenate([e.action for e in episodes]).astype(np.float64)
    for field, reduce in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)):
        np.testing.assert_allclose(manifest["stats"]["action"][field], reduce(actions, axis=0), atol=1e-9)

    decoded = list(iter_episodes(shard_set))
    assert [entry["index"] for entry, _ in decoded] == [0, 1, 2]
    for original, (_, episode) in zip(episodes, decoded, strict=True):
        for name in ("proprio", "action", "timestamps"):
            np.testing.assert_array_equal(getattr(episode, name), getattr(original, name))
            assert getattr(episode, name).dtype == getattr(original, name).dtype
        for camera, frames in original.frames.items():
            assert episode.frames[camera].shape == frames.shape
            error = episode.frames[camera].astype(np.float64) - frames
            psnr = 10 * np.log10(255**2 / np.mean(error**2))
            # JPEG at quality 95 on small images with hard edges.
            assert np.abs(error).mean() < 4.0 and psnr > 30.0, (camera, psnr)
        np.testing.assert_array_equal(episode.depth["fixed"], original.depth["fixed"])  # PNG is lossless
        for name in ("intrinsics", "extrinsics"):
            assert getattr(episode, name).keys() == getattr(original, name).keys()
            for camera, matrix in getattr(original, name).items():
                np.testing.assert_array_equal(getattr(episode, name)[camera], matrix)
        assert episode.metadata == original.metadata


def test_resolve_folder_glob_brace_and_single_shard(shard_dir):
    def episodes_of(spec):
        return [e["index"] for e in resolve_shards(spec).episodes]

    assert episodes_of(shard_dir) == episodes_of(shard_dir / "manifest.json") == [0, 1, 2]
    assert episodes_of(f"{shard_dir}/shard-*.tar") == [0, 1, 2]
    assert episodes_of(f"{shard_dir}/shard-{{000000..000001}}.tar") == [0, 1, 2]
    assert episodes_of(f"{shard_dir}/shard-000001.tar") == [2]
    with pytest.raises(ShardError, match=r"shard-000002\.tar: not a shard of .*manifest\.json"):
        resolve_shards(f"{shard_dir}/shard-{{000000..000007}}.tar")
    with pytest.raises(ShardError, match="no shard file matches"):
        resolve_shards(f"{shard_dir}/nothing-*.tar")


def test_writer_refuses_to_overwrite_and_replaces_when_asked(episodes, tmp_path):
    out = tmp_path / "set"
    write_shards(episodes, out, episodes_per_shard=1, progress=False)
    assert len(list(out.glob("*.tar"))) == 3
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_shards(episodes[:1], out, progress=False)
    write_shards(episodes[:1], out, progress=False, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "shard-000000.tar"]
    assert load_manifest(out / "manifest.json")["num_episodes"] == 1


def test_overwrite_replaces_only_the_shard_set(episodes, tmp_path):
    """Files in the folder that are not the set's (another tar, notes) survive an overwrite."""
    out = tmp_path / "set"
    write_shards(episodes, out, episodes_per_shard=1, progress=False)
    (out / "raw_recordings.tar").write_bytes(b"not a shard")
    (out / "notes.txt").write_text("calibrated 2026-12-01")
    write_shards(episodes[:1], out, progress=False, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == [
        "manifest.json",
        "notes.txt",
        "raw_recordings.tar",
        "shard-000000.tar",
    ]
    # Without a set there is nothing to refuse to overwrite.
    other = tmp_path / "other"
    other.mkdir()
    (other / "raw_recordings.tar").write_bytes(b"not a shard")
    write_shards(episodes[:1], other, progress=False)
    assert (other / "raw_recordings.tar").read_bytes() == b"not a shard"


def test_writer_rejects_a_frame_rate_that_is_not_positive(episodes, tmp_path):
    for fps in (0.0, -10.0, float("nan")):
        with pytest.raises(ValueError, match="fps must be a positive frame rate"):
            write_shards(episodes, tmp_path / "set", fps=fps, progress=False)
    assert not (tmp_path / "set").exists()


def test_the_manifest_records_where_the_episodes_came_from(episodes, shard_dir, tmp_path):
    source = {"generator": "cage.sim", "task": "transport", "expert_revision": 2}
    write_shards(episodes[:1], tmp_path / "set", progress=False, source=source)
    assert resolve_shards(tmp_path / "set").manifest["source"] == source
    assert "source" not in resolve_shards(shard_dir).manifest  # none given, none recorded
    with pytest.raises(ValueError, match="source must map names to JSON values"):
        write_shards(episodes[:1], tmp_path / "bad", progress=False, source={"when": object()})
    assert not (tmp_path / "bad").exists()


def test_a_manifest_whose_source_is_not_an_object_is_refused(copy_of_set):
    manifest = json.loads((copy_of_set / "manifest.json").read_text())
    (copy_of_set / "manifest.json").write_text(json.dumps({**manifest, "source": "sim"}))
    with pytest.raises(ShardError, match="manifest.json: field 'source' must be an object"):
        resolve_shards(copy_of_set)


def test_writer_leaves_nothing_half_written(episodes, tmp_path):
    def failing():
        yield from episodes[:2]
        raise RuntimeError("converter crashed")

    out = tmp_path / "new"
    with pytest.raises(RuntimeError, match="converter crashed"):
        write_shards(failing(), out, episodes_per_shard=1, progress=False)
    assert not out.exists()

    # A failing overwrite keeps the previous set intact; a bad episode is named by its position.
    existing = tmp_path / "existing"
    write_shards(episodes[:1], existing, progress=False)
    before = {p.name: p.read_bytes() for p in existing.iterdir()}
    bad = dataclasses.replace(episodes[1], action=episodes[1].action.copy())
    bad.action[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"episode 1: Episode\.action: contains NaN"):
        write_shards([episodes[0], bad], existing, progress=False, overwrite=True)
    assert {p.name: p.read_bytes() for p in existing.iterdir()} == before


def test_truncated_shard_is_named(copy_of_set):
    shard = copy_of_set / "shard-000000.tar"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    shard_set = resolve_shards(copy_of_set)
    # Cut inside a member: a corrupt tar; cut at a member's boundary: the episodes it loses.
    with pytest.raises(ShardError, match=r"shard-000000\.tar: .*truncated"):
        verify_shards(shard_set, ["fixed"])
    with pytest.raises(ShardError, match=r"shard-000000\.tar"):
        list(iter_episodes(shard_set))


def test_damaged_jpeg_in_a_shard_is_named(copy_of_set):
    rewrite_member(
        copy_of_set / "shard-000001.tar", "ep000002.rgb.in_hand.000004.jpg", lambda data: data[:100]
    )
    with pytest.raises(
        ShardError, match=r"shard-000001\.tar \[ep000002\]: cannot decode 'rgb\.in_hand\.000004\.jpg' \(.+\)"
    ):
        list(iter_episodes(resolve_shards(copy_of_set)))


@pytest.mark.parametrize("mode,subsampling", [("RGB", 0), ("RGB", 2), ("L", 0)])
def test_decode_jpeg_gives_the_pixels_pil_gives(mode, subsampling):
    """Training, recorded-episode evaluation and any image viewer see the same pixels of a frame."""
    pixels = np.random.default_rng(3).integers(0, 256, (24, 40, 3 if mode == "RGB" else 1), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels.squeeze(-1) if mode == "L" else pixels).save(
        buffer, "JPEG", quality=90, subsampling=subsampling
    )
    decoded = decode_jpeg(buffer.getvalue())
    assert decoded.shape == (24, 40, 3) and decoded.dtype == np.uint8
    np.testing.assert_array_equal(decoded, np.asarray(Image.open(buffer).convert("RGB")))


def test_shards_have_no_per_member_pax_headers(shard_dir):
    """A float mtime would give every member a PAX header, doubling the tar parsing of each read."""
    with tarfile.open(shard_dir / "shard-000000.tar") as tar:
        members = tar.getmembers()
    assert members and all(not m.pax_headers and isinstance(m.mtime, int) for m in members)


def test_shard_missing_a_camera_is_named(episodes, copy_of_set, tmp_path):
    # Same episodes without the in-hand camera, swapped in for the second shard.
    fixed_only = [
        dataclasses.replace(e, frames={"fixed": e.frames["fixed"]}, intrinsics={}) for e in episodes
    ]
    write_shards(fixed_only, tmp_path / "fixed_only", episodes_per_shard=2, progress=False)
    shutil.copy(tmp_path / "fixed_only" / "shard-000001.tar", copy_of_set / "shard-000001.tar")
    shard_set = resolve_shards(copy_of_set)
    with pytest.raises(ShardError, match=r"shard-000001\.tar: episode ep000002 has 0 'rgb\.in_hand' frames"):
        verify_shards(shard_set, ["fixed", "in_hand"])
    verify_shards(shard_set, ["fixed"])  # a spec that does not need the in-hand camera is served
    with pytest.raises(
        ShardError, match=r"shard-000001\.tar \[ep000002\]: missing 'rgb\.in_hand\.000000\.jpg'"
    ):
        list(iter_episodes(shard_set, cameras=["fixed", "in_hand"]))


def test_depth_without_intrinsics_is_left_out_by_default_and_refused_when_asked_for(
    episodes, shard_dir, tmp_path
):
    """RH20T's depth comes without intrinsics: reading such a set (replay, inspect) must not fail on it."""
    uncalibrated = [dataclasses.replace(e, intrinsics={}) for e in episodes]
    shard_set = resolve_shards(write_shards(uncalibrated, tmp_path / "set", progress=False).parent)
    assert shard_set.manifest["cameras"]["fixed"]["depth"]
    decoded = [episode for _, episode in iter_episodes(shard_set)]
    assert len(decoded) == NUM_EPISODES and all(episode.depth == {} for episode in decoded)
    with pytest.raises(ShardError, match="camera 'fixed' has no depth with intrinsics"):
        list(iter_episodes(shard_set, depth_cameras=["fixed"]))
    (_, calibrated), *_ = iter_episodes(resolve_shards(shard_dir))  # with intrinsics: decoded by default
    assert calibrated.depth["fixed"].shape == (NUM_FRAMES, SIZE, SIZE)
    ((_, in_hand_only),) = iter_episodes(resolve_shards(shard_dir), keys=["ep000000"], cameras=["in_hand"])
    assert in_hand_only.depth == {}  # only the decoded cameras' depth


@pytest.mark.parametrize(("damaged", "message"), [(b"{not json", "cannot read"), (b"[1, 2]", "holds a list")])
def test_damaged_metadata_in_a_shard_is_named(copy_of_set, damaged, message):
    rewrite_member(copy_of_set / "shard-000000.tar", "ep000001.metadata.json", lambda data: damaged)
    with pytest.raises(ShardError, match=rf"shard-000000\.tar \[ep000001\]: .*{message}"):
        list(iter_episodes(resolve_shards(copy_of_set)))


def test_nan_action_in_a_shard_is_named(copy_of_set):
    def poison(data):
        action = np.load(io.BytesIO(data))
        action[2, 0] = np.nan
        buffer = io.BytesIO()
        np.save(buffer, action)
        return buffer.getvalue()

    rewrite_member(copy_of_set / "shard-000001.tar", "ep000002.action.npy", poison)
    with pytest.raises(ShardError, match=r"shard-000001\.tar \[ep000002\]: Episode\.action: contains NaN"):
        list(iter_episodes(resolve_shards(copy_of_set)))


def test_image_size_contradicting_the_manifest_is_named(copy_of_set):
    manifest = json.loads((copy_of_set / "manifest.json").read_text())
    manifest["cameras"]["in_hand"]["width"] = SIZE + 8
    (copy_of_set / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        ShardError, match=r"^\S+ \[ep000000\]: 'rgb\.in_hand\.000000\.jpg' is 32x32 .* says 32x40"
    ):
        list(iter_episodes(resolve_shards(copy_of_set)))


@pytest.mark.parametrize(
    "field", ["fps", "stats.action.std", "cameras.fixed.height", "episodes.1.num_frames"]
)
def test_missing_manifest_field_is_named(copy_of_set, field):
    path = copy_of_set / "manifest.json"
    manifest = json.loads(path.read_text())
    *parents, leaf = field.split(".")
    node = manifest
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node[part]
    del node[leaf]
    path.write_text(json.dumps(manifest))
    with pytest.raises(ShardError, match=rf"manifest\.json: manifest is missing field '{field}'"):
        load_manifest(path)


def test_write_synthetic_returns_the_manifest(tmp_path):
    manifest = load_manifest(write_synthetic(str(tmp_path / "syn"), episodes=2, frames=3, image_size=16))
    assert (manifest["num_episodes"], manifest["num_frames"]) == (2, 6)
    assert sorted(manifest["cameras"]) == ["fixed", "in_hand"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda e: {"proprio": np.where(np.arange(10) == 0, np.inf, e.proprio)},
            r"Episode\.proprio: contains NaN",
        ),
        (lambda e: {"action": e.action[:-1]}, r"Episode\.action: expected shape \(6, 10\)"),
        (lambda e: {"timestamps": e.timestamps[::-1].copy()}, r"Episode\.timestamps: must be non-decreasing"),
        (
            lambda e: {"frames": {"fixed": e.frames["fixed"].astype(np.float32)}},
            r"Episode\.frames\['fixed'\]",
        ),
        (
            lambda e: {"frames": {"fixed.cam": e.frames["fixed"]}},
            r"Episode\.frames: camera name 'fixed\.cam'",
        ),
        (lambda e: {"depth": {"side": e.depth["fixed"]}}, r"Episode\.depth\['side'\]: no such camera"),
        (lambda e: {"action": np.zeros_like(e.action)}, r"Episode\.action: rot6d"),
        (  # an axis flip between camera conventions: a reflection, which no rigid transform is
            lambda e: {"extrinsics": {"fixed": e.extrinsics["fixed"] @ np.diag([1.0, 1.0, -1.0, 1.0])}},
            r"Episode\.extrinsics\['fixed'\]: the rotation .* is a reflection",
        ),
        (  # millimetres against metres in the rotation's place
            lambda e: {"extrinsics": {"fixed": e.extrinsics["fixed"] @ np.diag([2.0, 2.0, 2.0, 1.0])}},
            r"Episode\.extrinsics\['fixed'\]: the rotation .* is not orthonormal",
        ),
    ],
)
def test_episode_validate_names_the_field(episodes, change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(episodes[0], **change(episodes[0])).validate()


@pytest.mark.parametrize("cameras", [("fixed",), ("in_hand",), ("fixed", "in_hand")])
def test_synthetic_episodes_of_any_camera_subset_round_trip(cameras, tmp_path):
    """Each camera comes with exactly its own calibration; depth only with the fixed camera."""
    (episode,) = synthetic_episodes(1, frames_per_episode=3, image_size=16, cameras=cameras)
    assert tuple(episode.frames) == cameras and set(episode.intrinsics) == set(cameras)
    assert set(episode.depth) == set(episode.extrinsics) == {"fixed"} & set(cameras)
    write_shards([episode], tmp_path / "set", fps=10.0)
    ((_, loaded),) = iter_episodes(resolve_shards(tmp_path / "set"))
    for camera in cameras:
        np.testing.assert_array_equal(loaded.intrinsics[camera], episode.intrinsics[camera])
