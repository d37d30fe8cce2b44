"""`cage data convert rh20t` (cage/data/sources/rh20t.py) on small trees in RH20T's layout, written here:
the official filters, camera clocks tens of ms apart, poses and widths per platform, a corrupt frame,
cameras of another size, depth without intrinsics, and worker processes that die."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cage.cli import main
from cage.data.manifest import ShardError, check_cameras, resolve_shards
from cage.data.shards import iter_episodes
from cage.data.sources.poses import rotation_matrices
from cage.data.sources.report import REPORT_NAME
from cage.data.sources.rh20t import RH20TDemoError, _in_workers, convert_rh20t, read_demo
from tests import worker_jobs

T0 = 1_718_346_093_000  # ms
FIXED, IN_HAND = {1: "750612070851", 4: "f0172289"}, {1: "043322070878", 4: "045322071843"}


def write_demo(
    root: Path,
    name: str,
    steps: int,
    tcp: np.ndarray,
    widths: tuple,
    offset_ms: int = 30,
    rating: int = 3,
    skip_in_hand: int | None = None,
    pickled_timestamps: bool = False,
) -> Path:
    """A demo folder: a frame every 100 ms per camera, the in-hand clock ``offset_ms`` behind."""
    cfg = int(name.rsplit("_", 1)[1])
    demo = root / name
    fixed_ts = T0 + 100 * np.arange(steps)
    in_hand_ts = fixed_ts + offset_ms
    if skip_in_hand is not None:
        in_hand_ts = np.delete(in_hand_ts, skip_in_hand)
    for serial, stamps in ((FIXED[cfg], fixed_ts), (IN_HAND[cfg], in_hand_ts)):
        camera = demo / f"cam_{serial}"
        for folder in ("color", "tcp", "gripper_info", "gripper_command"):
            (camera / folder).mkdir(parents=True)
        for ts in stamps:
            i = int(ts - T0) // 100  # the step this frame was taken at
            Image.fromarray(np.full((12, 16, 3), 8 * i, np.uint8)).save(camera / "color" / f"{ts}.png")
            np.save(
                camera / "tcp" / f"{ts}.npy", np.concatenate([tcp[i], np.zeros(6)])
            )  # pose + force/torque
            np.save(camera / "gripper_info" / f"{ts}.npy", np.array([widths[0], 0.0, 1.0]))
            np.save(camera / "gripper_command" / f"{ts}.npy", np.array([widths[1], 0.0, 0.0]))
        if pickled_timestamps:  # RH20T's own: a pickled dict, which the converter does not unpickle
            np.save(camera / "timestamps.npy", {"color": list(stamps)}, allow_pickle=True)
    metadata = {"finish_time": int(fixed_ts[-1]), "rating": rating, "bad_calib_view": []}
    (demo / "metadata.json").write_text(json.dumps(metadata))
    return demo


def flexiv_poses(steps: int) -> np.ndarray:
    """xyz (m) + quaternion w first: a yaw turning from 0 to 0.5 rad while moving along x."""
    yaw = np.linspace(0.0, 0.5, steps)
    quaternion = np.stack([np.cos(yaw / 2), np.zeros(steps), np.zeros(steps), np.sin(yaw / 2)], axis=1)
    xyz = np.stack([np.linspace(0.4, 0.6, steps), np.full(steps, 0.1), np.full(steps, 0.2)], axis=1)
    return np.concatenate([xyz, quaternion], axis=1)


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("rh20t")
    write_demo(root, "task_0001_user_0001_scene_0001_cfg_0001", 30, flexiv_poses(30), (500, 1000),
               skip_in_hand=10, pickled_timestamps=True)  # fmt: skip
    write_demo(root, "task_0001_user_0001_scene_0002_cfg_0001", 30, flexiv_poses(30), (500, 1000), rating=1)
    corrupt = write_demo(root, "task_0001_user_0001_scene_0003_cfg_0001", 30, flexiv_poses(30), (500, 1000))
    (corrupt / f"cam_{FIXED[1]}" / "color" / f"{T0 + 500}.png").write_bytes(b"not a png")
    rotvec = np.tile([0.0, 0.0, 0.3], (20, 1))
    ur5 = np.concatenate([np.tile([0.5, -0.2, 0.15], (20, 1)), rotvec], axis=1)
    (root / "RH20T_cfg4").mkdir()
    write_demo(root / "RH20T_cfg4", "task_0002_user_0003_scene_0001_cfg_0004", 20, ur5, (51, 204))
    manifest = convert_rh20t(str(root), str(root / "shards"))
    shard_set = resolve_shards(Path(manifest).parent)
    episodes = [episode for _, episode in iter_episodes(shard_set)]
    report = json.loads((shard_set.manifest_path.parent / REPORT_NAME).read_text())
    return {"episodes": episodes, "report": report}


def test_the_official_filters_and_a_corrupt_frame_drop_demos_with_their_reasons(converted) -> None:
    report = converted["report"]
    assert [e["demo"] for e in report["episodes"]] == [
        "task_0001_user_0001_scene_0001_cfg_0001", "task_0002_user_0003_scene_0001_cfg_0004"
    ]  # fmt: skip
    reasons = {d["demo"]: d["reason"] for d in report["dropped"]}
    assert "rating 1" in reasons["task_0001_user_0001_scene_0002_cfg_0001"]
    assert f"{T0 + 500}.png: cannot decode" in reasons["task_0001_user_0001_scene_0003_cfg_0001"]


def test_cameras_align_by_nearest_timestamp_within_the_tolerance(converted) -> None:
    episode, entry = converted["episodes"][0], converted["report"]["episodes"][0]
    # The common window drops each camera's first and last frame (steps 0 and 29); step 10's in-hand frame
    # is missing and its nearest neighbour is 70 ms away: dropped and counted.
    steps = [s for s in range(1, 29) if s != 10]
    assert entry["frames"] == len(steps) == episode.num_frames and entry["dropped_unaligned"] == 1
    assert entry["timestamps_from_file_names"] == [
        "fixed",
        "in_hand",
    ]  # the pickled timestamps.npy is not read
    assert np.allclose(episode.timestamps, (np.array(steps) - 1) * 0.1)
    for camera in ("fixed", "in_hand"):  # each frame's grey level says which step it was taken at
        assert np.allclose(episode.frames[camera][:, 0, 0, 0], [8 * s for s in steps], atol=2), camera


def test_flexiv_poses_and_dahuan_widths_in_metres(converted) -> None:
    episode = converted["episodes"][0]
    steps = [s for s in range(1, 29) if s != 10]
    poses = flexiv_poses(30)[steps]
    rotation = rotation_matrices(poses[:, 3:], "quat_wxyz")
    assert np.allclose(episode.proprio[:, :3], poses[:, :3], atol=1e-6)
    assert np.allclose(episode.proprio[:, 3:9], rotation[:, :2, :].reshape(-1, 6), atol=1e-6)
    assert np.allclose(episode.proprio[:, 9], 0.0475) and np.allclose(episode.action[:, 9], 0.095)
    # No commanded pose in RH20T: the action is the next step's measured pose; the last repeats.
    assert np.allclose(episode.action[:-1, :9], episode.proprio[1:, :9]) and np.allclose(
        episode.action[-1], episode.action[-2]
    )


def test_ur5_poses_are_aligned_and_robotiq_widths_decoded(converted) -> None:
    episode = converted["episodes"][1]
    assert np.allclose(
        episode.proprio[:, :3], [-0.5, 0.2, 0.15], atol=1e-6
    )  # UR5's base x and y point the other way
    turn = rotation_matrices(np.array([[0.0, 0.0, 0.3]]), "axis_angle")[0]
    tcp_alignment = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    expected = np.diag([-1.0, -1.0, 1.0]) @ turn @ tcp_alignment
    assert np.allclose(episode.proprio[0, 3:9], expected[:2].reshape(-1), atol=1e-6)
    assert np.allclose(episode.proprio[:, 9], (255 - 51) / 255 * 0.085)
    assert np.allclose(episode.action[:, 9], (255 - 204) / 255 * 0.085)
    assert (
        episode.metadata["robot"] == "ur5" and episode.metadata["cameras"]["in_hand"] == f"cam_{IN_HAND[4]}"
    )


def test_a_folder_that_is_not_rh20t_shaped_is_one_clear_error(tmp_path, capsys) -> None:
    (tmp_path / "demo_1").mkdir()
    assert main(["data", "convert", "rh20t", "--root", str(tmp_path), "--out", str(tmp_path / "shards")]) == 2
    assert "no task_XXXX_user_XXXX_scene_XXXX_cfg_XXXX demo folders" in capsys.readouterr().err


def test_a_demo_whose_cameras_never_align_is_dropped_with_its_reason(tmp_path) -> None:
    """No in-hand frame within the tolerance of any fixed frame: the demo's own error (which the converter
    records as the reason it was dropped), not a failure of the whole conversion."""
    demo = write_demo(tmp_path, "task_0001_user_0001_scene_0001_cfg_0001", 30, flexiv_poses(30), (500, 1000))
    with pytest.raises(RH20TDemoError, match=rf"{demo.name}: fewer than 2 time steps .* within 10 ms$"):
        read_demo(demo, None, 10.0, False, None)


def test_a_demo_whose_cameras_differ_from_the_first_kept_one_is_dropped_naming_it(tmp_path) -> None:
    """Another image size (no --resize): dropped with its reason, not a failure of the whole conversion
    in write_shards that names neither demo."""
    names = [f"task_0001_user_0001_scene_000{i}_cfg_0001" for i in (1, 2, 3)]
    write_demo(tmp_path, names[0], 15, flexiv_poses(15), (500, 1000), rating=1)  # dropped: not the first
    for name in names[1:]:
        write_demo(tmp_path, name, 15, flexiv_poses(15), (500, 1000))
    for path in (tmp_path / names[2] / f"cam_{FIXED[1]}" / "color").iterdir():
        with Image.open(path) as image:
            image.resize((32, 24)).save(path)
    manifest = convert_rh20t(str(tmp_path), str(tmp_path / "shards"))
    report = json.loads((Path(manifest).parent / REPORT_NAME).read_text())
    assert [e["demo"] for e in report["episodes"]] == [names[1]]
    reasons = {d["demo"]: d["reason"] for d in report["dropped"]}
    assert reasons[names[2]] == (
        f"{tmp_path / names[2]}: cameras differ from the first kept demo's ({names[1]}): "
        "fixed.height is 24, not 12; fixed.width is 32, not 16; every demo needs the same (--resize: one "
        "shorter side for all)"
    )


def test_depth_without_intrinsics_is_said_and_a_set_with_it_still_reads(tmp_path) -> None:
    demo = write_demo(tmp_path, "task_0001_user_0001_scene_0001_cfg_0001", 15, flexiv_poses(15), (500, 1000))
    camera = demo / f"cam_{FIXED[1]}"
    (camera / "depth").mkdir()
    for path in (camera / "color").iterdir():
        Image.fromarray(np.full((12, 16), 700, np.uint16)).save(camera / "depth" / path.name)
    with pytest.warns(UserWarning, match=r"depth is stored without intrinsics .*\(RISE-lite\) cannot use it"):
        manifest = convert_rh20t(str(tmp_path), str(tmp_path / "shards"), depth=True)
    shard_set = resolve_shards(Path(manifest).parent)
    fixed = shard_set.manifest["cameras"]["fixed"]
    assert fixed["depth"] and not fixed["intrinsics"]
    ((_, episode),) = iter_episodes(shard_set)  # what replay and inspect read: the depth left out
    assert episode.depth == {} and episode.num_frames == 13
    with pytest.raises(ShardError, match="camera 'fixed' has no depth with intrinsics"):
        check_cameras(shard_set, ["fixed"], ["fixed"])  # what a point-cloud policy's data asks for


def run_briefly(results, seconds: float = 60.0) -> tuple[list, BaseException | None]:
    """Consume ``results`` in a thread: what it gave and raised, or a failure if it is still waiting."""
    got: list = []
    raised: list[BaseException] = []

    def consume() -> None:
        try:
            got.extend(results)
        except BaseException as exc:
            raised.append(exc)

    thread = threading.Thread(target=consume, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still waiting after {seconds} s: a dead worker hangs the conversion"
    return got, raised[0] if raised else None


def test_a_worker_that_dies_is_an_error_naming_its_demo_not_a_hang() -> None:
    names = ["demo_a", "demo_b", "demo_c", "demo_d"]
    got, raised = run_briefly(_in_workers(worker_jobs.exit_in_job_one, [0, 1, 2, 3], names, 2))
    assert got == [0]  # demo_a finished before demo_b's worker died
    assert isinstance(raised, ChildProcessError), raised
    assert str(raised).startswith("demo demo_b: a worker process died converting it")
    assert "out of memory" in str(raised) and "try fewer --workers" in str(raised)


def test_workers_give_the_results_in_job_order() -> None:
    names = ["demo_a", "demo_b", "demo_c", "demo_d"]
    got, raised = run_briefly(_in_workers(worker_jobs.later_jobs_finish_first, [0, 1, 2, 3], names, 2))
    assert raised is None and got == [0, 10, 20, 30]
