"""LeRobot folders (v2.1, v3.0) -> cage shards (cage/data/sources/lerobot.py and poses.py).

The datasets are written here: two episodes, two cameras, mp4 video encoded with PyAV whose frames show
their own number as 8 big black/white blocks (readable after lossy video and JPEG), parquet rows with an
end-effector state [x, y, z, qx, qy, qz, qw, gripper] and an action [qw, qx, qy, qz, x, y, z, gripper]
in millimetres.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from fractions import Fraction

import numpy as np
import pytest

av = pytest.importorskip("av")
pa = pytest.importorskip("pyarrow")
import pyarrow.parquet as pq  # noqa: E402

from cage.cli import main  # noqa: E402
from cage.data.shards import iter_episodes, resolve_shards  # noqa: E402
from cage.data.sources.lerobot import LeRobotSource, convert_lerobot  # noqa: E402
from cage.data.sources.poses import PoseMapping, rotation_matrices  # noqa: E402
from cage.data.sources.report import REPORT_NAME  # noqa: E402
from cage.data.sources.video import decode_frames  # noqa: E402

FPS = 10
LENGTHS = (24, 30)
GAP = 3  # frames between the two episodes of a v3.0 video: only from_timestamp finds episode 1
HEIGHT, WIDTH, BLOCK = 64, 96, 16
KEYS = {"fixed": "observation.images.top", "in_hand": "observation.images.wrist"}
CAMERAS = ",".join(f"{name}={key}" for name, key in KEYS.items())
TASKS = ["pick the cube", "place the cube"]
STATE = PoseMapping(position=[0, 1, 2], rotation=[3, 4, 5, 6], rotation_format="quat_xyzw", gripper=7)
ACTION = PoseMapping(
    position=[4, 5, 6], rotation=[0, 1, 2, 3], rotation_format="quat_wxyz", gripper=7,
    position_scale=0.001, gripper_scale=0.001,
)  # fmt: skip
PATHS = {
    "v2.1": ("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
             "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"),
    "v3.0": ("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
             "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"),
}  # fmt: skip
PAD_CODE = 255


def code(camera: int, episode: int, frame: int) -> int:
    return frame + 64 * episode + 128 * camera


def blocks() -> list[tuple[slice, slice]]:
    per_row = WIDTH // BLOCK
    return [
        (slice(r * BLOCK, (r + 1) * BLOCK), slice(c * BLOCK, (c + 1) * BLOCK))
        for r, c in (divmod(bit, per_row) for bit in range(8))
    ]


def pattern(value: int) -> np.ndarray:
    frame = np.full((HEIGHT, WIDTH, 3), 128, np.uint8)
    for bit, (rows, cols) in enumerate(blocks()):
        frame[rows, cols] = 230 if value >> bit & 1 else 25
    return frame


def read_code(frame: np.ndarray) -> int:
    inner = [(slice(r.start + 4, r.stop - 4), slice(c.start + 4, c.stop - 4)) for r, c in blocks()]
    return sum(int(frame[r, c].mean() > 128) << bit for bit, (r, c) in enumerate(inner))


def write_video(path, codes, codec: str = "mpeg4", options: dict | None = None, scale: int = 1) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream(codec, rate=FPS, options=options or {})  # mpeg4: in every FFmpeg build
        stream.width, stream.height, stream.pix_fmt = WIDTH * scale, HEIGHT * scale, "yuv420p"
        for i, value in enumerate(codes):
            image = pattern(value).repeat(scale, axis=0).repeat(scale, axis=1)
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts, frame.time_base = i, Fraction(1, FPS)
            container.mux(stream.encode(frame))
        container.mux(stream.encode())


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (N, 4) xyzw quaternions."""
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by + ay * bw + az * bx - ax * bz,
            aw * bz + az * bw + ax * by - ay * bx,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=1,
    )


def rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def trajectory(episode: int, length: int):
    """LeRobot rows (state (T, 8), action (T, 8)) and the cage poses (T, 10) they stand for."""
    s = np.arange(length) / (length - 1)
    yaw, tilt = (1.2 if episode == 0 else -0.9) * s, 0.3 * s
    sy, cy, st, ct = np.sin(yaw / 2), np.cos(yaw / 2), np.sin(tilt / 2), np.cos(tilt / 2)
    zeros = np.zeros(length)
    yaw_q, tilt_q = np.stack([zeros, zeros, sy, cy], 1), np.stack([st, zeros, zeros, ct], 1)
    q = quat_mul(quat_mul(yaw_q, tilt_q), np.tile([0.0, 1.0, 0.0, 0.0], (length, 1)))  # Rz Rx Ry(pi)
    q[1::2] *= -1  # q and -q are the same rotation
    xyz = np.stack([0.4 + 0.1 * s, -0.1 + 0.2 * s * (episode + 1), 0.25 - 0.1 * s], 1)
    width = 0.08 - 0.05 * s
    matrices = np.stack([rot("z", a) @ rot("x", b) @ rot("y", np.pi) for a, b in zip(yaw, tilt, strict=True)])
    poses = np.concatenate([xyz, matrices[:, :2].reshape(-1, 6), width[:, None]], 1)
    state = np.concatenate([xyz, q, width[:, None]], 1)
    ahead = np.minimum(np.arange(length) + 1, length - 1)  # the command leads by one frame
    action = np.concatenate([q[ahead][:, [3, 0, 1, 2]], 1000 * xyz[ahead], 1000 * width[ahead, None]], 1)
    return state.astype(np.float32), action.astype(np.float32), poses, poses[ahead]


def episode_table(episode: int, length: int, offset: int):
    state, action, _, _ = trajectory(episode, length)
    return pa.table(
        {
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 8),
            "action": pa.array(action.tolist(), pa.list_(pa.float32())),
            "timestamp": pa.array(np.arange(length, dtype=np.float32) / np.float32(FPS)),
            "frame_index": pa.array(np.arange(length), pa.int64()),
            "episode_index": pa.array(np.full(length, episode), pa.int64()),
            "index": pa.array(offset + np.arange(length), pa.int64()),
            "task_index": pa.array(np.full(length, episode), pa.int64()),
        }
    )


def write_info(root, version: str, state_names=None) -> None:
    def vector(names):
        return {"dtype": "float32", "shape": [8], "names": names}

    features = {
        "observation.state": vector(state_names or ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]),
        "action": vector(["qw", "qx", "qy", "qz", "x_mm", "y_mm", "z_mm", "gripper_mm"]),
        **{k: {"dtype": "video", "shape": [HEIGHT, WIDTH, 3], "names": ["height", "width", "channels"]}
           for k in KEYS.values()},
        **{k: {"dtype": "int64", "shape": [1], "names": None}
           for k in ("frame_index", "episode_index", "index", "task_index")},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    }  # fmt: skip
    data_path, video_path = PATHS[version]
    info = {"codebase_version": version, "robot_type": "test_arm", "fps": FPS, "chunks_size": 1000}
    info.update(total_episodes=len(LENGTHS), features=features, data_path=data_path, video_path=video_path)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))


def jsonl(rows) -> str:
    return "".join(json.dumps(row) + "\n" for row in rows)


def write_v21(root):
    write_info(root, "v2.1")
    (root / "meta" / "tasks.jsonl").write_text(
        jsonl({"task_index": i, "task": t} for i, t in enumerate(TASKS))
    )
    episodes = ({"episode_index": e, "tasks": [TASKS[e]], "length": n} for e, n in enumerate(LENGTHS))
    (root / "meta" / "episodes.jsonl").write_text(jsonl(episodes))
    for e, length in enumerate(LENGTHS):
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(episode_table(e, length, sum(LENGTHS[:e])), path)
        for c, key in enumerate(KEYS.values()):
            write_video(
                root / f"videos/chunk-000/{key}/episode_{e:06d}.mp4", [code(c, e, i) for i in range(length)]
            )
    return root


def write_v30(root):
    write_info(root, "v3.0")
    # As pandas writes lerobot's tasks DataFrame: the task strings are its (unnamed) index.
    pq.write_table(
        pa.table({"task_index": [0, 1], "__index_level_0__": TASKS}), root / "meta" / "tasks.parquet"
    )
    data = root / "data/chunk-000/file-000.parquet"
    data.parent.mkdir(parents=True)
    pq.write_table(
        pa.concat_tables([episode_table(e, n, sum(LENGTHS[:e])) for e, n in enumerate(LENGTHS)]), data
    )
    starts = [0.0, (LENGTHS[0] + GAP) / FPS]
    for c, key in enumerate(KEYS.values()):
        codes = [code(c, 0, i) for i in range(LENGTHS[0])] + [PAD_CODE] * GAP
        write_video(
            root / f"videos/{key}/chunk-000/file-000.mp4", codes + [code(c, 1, i) for i in range(LENGTHS[1])]
        )
    rows = []
    for e, length in enumerate(LENGTHS):
        row = {"episode_index": e, "tasks": [TASKS[e]], "length": length, "data/chunk_index": 0}
        row.update({"data/file_index": 0, "dataset_from_index": sum(LENGTHS[:e])})
        row.update({"dataset_to_index": sum(LENGTHS[: e + 1]), "stats/action/mean": [0.0] * 8})
        for key in KEYS.values():
            row.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0})
            row.update({f"videos/{key}/from_timestamp": starts[e]})
            row.update({f"videos/{key}/to_timestamp": starts[e] + length / FPS})
        rows.append(row)
    episodes = root / "meta/episodes/chunk-000/file-000.parquet"
    episodes.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), episodes)
    return root


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("lerobot")
    return {"v2.1": write_v21(base / "v21"), "v3.0": write_v30(base / "v30")}


@pytest.fixture
def copy_of(datasets, tmp_path):
    return lambda version: shutil.copytree(datasets[version], tmp_path / f"copy-{version}")


def read_back(out):
    return [episode for _, episode in iter_episodes(resolve_shards(out))]


def check_episode(episode, e: int) -> None:
    _, _, proprio, action = trajectory(e, LENGTHS[e])
    assert episode.num_frames == LENGTHS[e]
    expected_t = (np.arange(LENGTHS[e], dtype=np.float32) / np.float32(FPS)).astype(np.float64)
    np.testing.assert_allclose(episode.timestamps, expected_t, atol=1e-7)
    np.testing.assert_allclose(episode.proprio, proprio, atol=2e-6)
    np.testing.assert_allclose(episode.action, action, atol=2e-6)
    for c, camera in enumerate(KEYS):
        assert [read_code(f) for f in episode.frames[camera]] == [code(c, e, i) for i in range(LENGTHS[e])]
    assert (episode.metadata["episode_index"], episode.metadata["task"]) == (e, TASKS[e])


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_round_trip(datasets, tmp_path, version):
    out = tmp_path / "shards"
    manifest = convert_lerobot(str(datasets[version]), str(out), CAMERAS, STATE, ACTION)
    assert manifest == str(out / "manifest.json")
    episodes = read_back(out)
    assert len(episodes) == 2
    for e, episode in enumerate(episodes):
        check_episode(episode, e)
    # A known rotation: frame 0 of episode 0 is the tool pointing down, 180 degrees about y.
    np.testing.assert_allclose(episodes[0].proprio[0, 3:9], [-1, 0, 0, 0, 1, 0], atol=1e-6)
    shard_set = resolve_shards(out)
    assert shard_set.manifest["fps"] == FPS
    assert list(shard_set.manifest["cameras"]) == list(KEYS)
    report = json.loads((out / REPORT_NAME).read_text())
    assert report["dropped"] == [] and report["codebase_version"] == version
    assert report["episodes"] == [{"index": 0, "episode_index": 0}, {"index": 1, "episode_index": 1}]


def test_command_line_parses_the_mapping(datasets, tmp_path, capsys):
    out = tmp_path / "shards"
    state = ["--state.position", "[0,1,2]", "--state.rotation", "[3,4,5,6]", "--state.gripper", "7"]
    args = ["data", "convert", "lerobot", "--root", str(datasets["v3.0"]), "--out", str(out)]
    args += ["--cameras", CAMERAS, *state, "--state.rotation_format", "quat_xyzw"]
    args += ["--action", json.dumps(asdict(ACTION)), "--episodes", "[1]"]
    assert main(args) == 0
    assert capsys.readouterr().out.strip() == str(out / "manifest.json")
    (episode,) = read_back(out)
    check_episode(episode, 1)


def test_rotation_conventions():
    s = np.sqrt(0.5)
    rz90 = rot("z", np.pi / 2)
    np.testing.assert_allclose(rotation_matrices(np.array([[0, 0, s, s]]), "quat_xyzw")[0], rz90, atol=1e-12)
    # The same four numbers read scalar-first: 180 degrees about (0, 1, 1) / sqrt(2).
    half_turn = np.array([[-1, 0, 0], [0, 0, 1], [0, 1, 0]])
    np.testing.assert_allclose(
        rotation_matrices(np.array([[0, 0, s, s]]), "quat_wxyz")[0], half_turn, atol=1e-12
    )
    np.testing.assert_allclose(
        rotation_matrices(np.array([[0, 0, np.pi / 2]]), "axis_angle")[0], rz90, atol=1e-12
    )
    np.testing.assert_allclose(
        rotation_matrices(np.array([[0, 0, 90]]), "axis_angle", degrees=True)[0], rz90, atol=1e-12
    )
    np.testing.assert_allclose(rotation_matrices(np.zeros((1, 3)), "axis_angle")[0], np.eye(3), atol=1e-12)
    a, b, c = 0.3, -1.1, 2.0
    expected = rot("z", c) @ rot("y", b) @ rot("x", a)  # fixed axes x, then y, then z
    np.testing.assert_allclose(
        rotation_matrices(np.array([[a, b, c]]), "euler", "xyz")[0], expected, atol=1e-12
    )
    np.testing.assert_allclose(
        rotation_matrices(np.array([[c, b, a]]), "euler", "ZYX")[0], expected, atol=1e-12
    )
    rows = expected[:2].reshape(1, 6)
    np.testing.assert_allclose(rotation_matrices(expected.reshape(1, 9), "matrix")[0], expected, atol=1e-12)
    np.testing.assert_allclose(rotation_matrices(rows, "rot6d")[0], expected, atol=1e-12)
    columns = expected[:, :2].T.reshape(1, 6)
    np.testing.assert_allclose(rotation_matrices(columns, "rot6d_columns")[0], expected, atol=1e-12)
    pose = PoseMapping([0, 1, 2], [3, 4, 5, 6], "quat_xyzw", 7, position_scale=0.001).to_pose10(
        np.array([[100.0, 200.0, 300.0, 0, 0, s, s, 0.05]])
    )
    np.testing.assert_allclose(pose[0], [0.1, 0.2, 0.3, *rz90[:2].ravel(), 0.05], atol=1e-7)


def test_decoding_is_nearest_frame_within_half_a_period(datasets):
    video = datasets["v2.1"] / "videos/chunk-000/observation.images.top/episode_000000.mp4"
    times = np.arange(LENGTHS[0]) / FPS
    frames = decode_frames(video, times + 0.04, FPS, "episode 0")  # nearer its own frame than the next
    assert [read_code(f) for f in frames] == [code(0, 0, i) for i in range(LENGTHS[0])]
    with pytest.raises(ValueError, match=r"episode_000000\.mp4: frame 24 .*half a frame period"):
        decode_frames(video, np.arange(LENGTHS[0] + 2) / FPS, FPS, "episode 0")


@pytest.mark.parametrize(
    ("codec", "options"), [("libsvtav1", {"g": "2", "crf": "30"}), ("libx264", {"g": "5", "bf": "3"})]
)
def test_decoding_reordered_codecs(tmp_path, codec, options):
    """LeRobot's own AV1 settings and H.264 with B-frames (decode order differs from presentation order)."""
    if codec not in av.codecs_available:
        pytest.skip(f"this PyAV build has no {codec} encoder")
    video = tmp_path / "file-000.mp4"
    first, second = [code(0, 0, i) for i in range(LENGTHS[0])], [code(0, 1, i) for i in range(LENGTHS[1])]
    write_video(video, first + [PAD_CODE] * GAP + second, codec, options)
    start = (LENGTHS[0] + GAP) / FPS
    frames = decode_frames(video, start + np.arange(LENGTHS[1]) / FPS, FPS, "episode 1")
    assert [read_code(f) for f in frames] == second


def test_missing_video_drops_the_episode(copy_of, tmp_path, capsys):
    root = copy_of("v2.1")
    (root / "videos/chunk-000/observation.images.wrist/episode_000001.mp4").unlink()
    out = tmp_path / "shards"
    convert_lerobot(str(root), str(out), CAMERAS, STATE, ACTION)
    (episode,) = read_back(out)
    check_episode(episode, 0)
    (dropped,) = json.loads((out / REPORT_NAME).read_text())["dropped"]
    assert dropped["episode_index"] == 1 and "episode_000001.mp4: no such video" in dropped["reason"]
    assert "dropped 1 of 2 episodes" in capsys.readouterr().err


def test_an_episode_of_another_video_size_is_dropped_naming_it(copy_of, tmp_path):
    """write_shards would refuse it as "episode 1", without its LeRobot index, and convert nothing."""
    root = copy_of("v2.1")
    key = KEYS["in_hand"]
    write_video(root / f"videos/chunk-000/{key}/episode_000001.mp4", [0] * LENGTHS[1], scale=2)
    out = tmp_path / "shards"
    convert_lerobot(str(root), str(out), CAMERAS, STATE, ACTION)
    (episode,) = read_back(out)
    check_episode(episode, 0)
    (dropped,) = json.loads((out / REPORT_NAME).read_text())["dropped"]
    assert dropped["episode_index"] == 1 and dropped["reason"].startswith(
        f"{root} episode 1: cameras differ from the first kept episode's (episode 0): "
        f"in_hand.height is {2 * HEIGHT}, not {HEIGHT}; in_hand.width is {2 * WIDTH}, not {WIDTH}"
    )


def test_nan_state_drops_the_episode(copy_of, tmp_path):
    root = copy_of("v3.0")
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    state = np.stack(table["observation.state"].to_numpy(zero_copy_only=False)).astype(np.float32)
    state[3, 0] = np.nan  # episode 0, frame 3
    column = pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 8)
    pq.write_table(table.set_column(0, "observation.state", column), path)
    out = tmp_path / "shards"
    convert_lerobot(str(root), str(out), CAMERAS, STATE, ACTION)
    (episode,) = read_back(out)
    check_episode(episode, 1)
    (dropped,) = json.loads((out / REPORT_NAME).read_text())["dropped"]
    assert dropped["episode_index"] == 0
    assert "file-000.parquet (episode 0): column 'observation.state' has NaN or inf" in dropped["reason"]
    with pytest.raises(ValueError, match="has NaN or inf"):
        convert_lerobot(str(root), str(tmp_path / "strict"), CAMERAS, STATE, ACTION, strict=True)
    with pytest.raises(ValueError, match="none of the 1 episodes could be converted"):
        convert_lerobot(str(root), str(tmp_path / "none"), CAMERAS, STATE, ACTION, episodes=[0])


def test_joint_space_and_misfit_mappings_are_refused(copy_of):
    root = copy_of("v2.1")
    with pytest.raises(ValueError, match=r"features\.observation\.state has shape \[8\].*do not fit"):
        LeRobotSource(root, CAMERAS, PoseMapping([0, 1, 2], [3, 4, 5, 6], "quat_xyzw", gripper=8))
    with pytest.raises(ValueError, match="3 position indices"):
        LeRobotSource(root, CAMERAS, PoseMapping([0, 1, 2], [3, 4, 5], "quat_xyzw", gripper=7))
    write_info(root, "v2.1", state_names=[f"joint_{i}" for i in range(7)] + ["gripper"])
    with pytest.raises(ValueError, match="looks like joint space .*end-effector poses") as error:
        LeRobotSource(root, CAMERAS, STATE, ACTION)
    assert "info.json: features.observation.state" in str(error.value)


def test_wrong_camera_key_is_one_clear_error(datasets):
    root = datasets["v2.1"]
    with pytest.raises(ValueError) as error:
        LeRobotSource(root, "fixed=observation.images.nope", STATE)
    message = str(error.value)
    assert str(root / "meta" / "info.json") in message and "'observation.images.nope'" in message
    assert "video features: observation.images.top, observation.images.wrist" in message
    with pytest.raises(ValueError, match="NAME=VIDEO_KEY"):
        LeRobotSource(root, "observation.images.top", STATE)
