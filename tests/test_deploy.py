"""The deployment runtime (cage/deploy): the loop drives the simulator at its rate with the policy in its own
process and logs latencies; a killed inference process and late predictions make the arm hold and stop."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cage import constants as K
from cage.cli import main
from cage.deploy import DeployConfig, InferenceProcess, SimRig, run_loop
from cage.deploy.inference_process import InferenceError
from cage.deploy.session import deploy_sim
from cage.evaluation.control import PostProcess
from tests.test_policy_cage import tiny_cage
from tests.test_policy_inference import tiny_rise_lite


@pytest.fixture(scope="module")
def policy_folder(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("deploy") / "policy"
    tiny_cage(obs_horizon=2).save_pretrained(folder)
    return folder


def test_cage_deploy_drives_the_simulator_at_its_rate_and_logs_latency(
    policy_folder, tmp_path, capsys
) -> None:
    code = main(["deploy", "--policy", str(policy_folder), "--robot", "sim", "--task", "transport",
                 "--config.max_steps", "12", "--config.ready_ticks", "2", "--precision", "bf16-mixed",
                 "--out", str(tmp_path)])  # fmt: skip
    assert code == 0
    log = json.loads((tmp_path / "deploy_log.json").read_text())
    assert log["precision"] == "bf16-mixed"
    assert (
        log["steps"] == 12
        and log["stopped_by"] == "max_steps"
        and set(log["stages"]) == {"reach", "grasp", "drop"}
    )
    steps = [p["step"] for p in log["predictions"]]
    assert steps[0] == 0 and steps == sorted(set(steps)) and all(s % 4 == 0 for s in steps)  # every 4th tick
    assert all(p["latency_s"] > 0 for p in log["predictions"])
    assert len(steps) + log["skipped_requests"] >= 2  # a request every 4th tick, or a skip while one runs
    # Never faster than 10 Hz (a late tick is followed by a full period, not a burst); how much slower
    # depends on the machine: the log says, a test does not.
    assert len(log["periods_s"]) == 11 and min(log["periods_s"]) >= 0.099
    assert log["holds"] >= 1  # the first tick, before any chunk has arrived
    printed = capsys.readouterr().out
    assert "prediction latency" in printed and "stages: reach" in printed
    # A second session does not replace the first one's log unless asked to (and then before it starts).
    code = main(["deploy", "--policy", str(policy_folder), "--robot", "sim", "--out", str(tmp_path)])
    assert code == 2 and "already holds the log of a deployment session" in capsys.readouterr().err
    assert json.loads((tmp_path / "deploy_log.json").read_text()) == log


def test_a_schedule_the_policy_chunks_cannot_cover_is_refused_before_the_session(tmp_path) -> None:
    folder = tmp_path / "policy"
    tiny_cage(obs_horizon=2, action_horizon=4).save_pretrained(folder)
    config = DeployConfig(inference_interval=8, ensemble_horizon=12)
    with pytest.raises(ValueError, match=r"policy: T_a = 4 predicted steps: need 1 <= inference_interval"):
        deploy_sim(folder, config=config, out=str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()


def test_a_level_the_levels_file_lacks_is_one_error_listing_its_levels(
    policy_folder, tmp_path, capsys
) -> None:
    with pytest.raises(
        ValueError, match=r"unknown level\(s\) \['L9'\] in levels 'default'; it defines \['L0', "
    ):
        SimRig("transport", "L9", image_size=32)
    code = main(["deploy", "--policy", str(policy_folder), "--level", "L9", "--out", str(tmp_path / "out")])
    error = capsys.readouterr().err
    assert code == 2 and "unknown level(s) ['L9'] in levels 'default'; it defines ['L0', 'L1_bg'" in error
    assert not (tmp_path / "out").exists()


def test_an_inference_process_that_dies_while_loading_is_reported_at_once(tmp_path) -> None:
    """Killed or out of memory before a word: the start-up wait ends then, not at its timeout."""
    import multiprocessing

    inference = InferenceProcess.__new__(InferenceProcess)
    context = multiprocessing.get_context("spawn")
    inference.requests, inference.results = context.Queue(maxsize=1), context.Queue()
    inference.process = context.Process(target=os._exit, args=(3,), daemon=True)
    inference.process.start()
    start = time.monotonic()
    with pytest.raises(InferenceError, match=r"died while loading .*policy \(exit code 3\)"):
        inference._first_message(tmp_path / "policy", timeout_s=120.0)
    assert time.monotonic() - start < 60.0  # it did not wait for the timeout
    with pytest.raises(ValueError, match="threads >= 1"):
        InferenceProcess(tmp_path / "policy", threads=0)


def test_a_killed_inference_process_holds_and_stops_the_arm(policy_folder) -> None:
    rig = SimRig("transport", image_size=32)
    inference = InferenceProcess(policy_folder)
    try:
        config = DeployConfig(max_steps=40, ready_ticks=1, hz=20.0)
        log = run_loop(rig.robot, rig.gripper, rig.cameras, inference, 2, config, PostProcess(),
                       on_tick=lambda step: step == 3 and inference.process.kill())  # fmt: skip
    finally:
        inference.close()
        rig.close()
    assert log.stopped_by == "inference" and "died" in log.error and 4 <= log.steps < 40
    assert rig.robot.stopped


def test_a_policy_that_predicts_nan_stops_the_session_before_the_arm_moves(tmp_path) -> None:
    policy = tiny_cage(obs_horizon=2)
    with torch.no_grad():
        for weight in policy.parameters():  # the normalizer stays valid, every prediction is NaN
            weight.fill_(float("nan"))
    policy.save_pretrained(tmp_path / "nan")
    arm = RecordingArm()
    inference = InferenceProcess(tmp_path / "nan")
    try:
        config = DeployConfig(max_steps=40, hz=20.0, ready_pose=None)
        log = run_loop(arm, StillGripper(), {"fixed": BlackCamera(), "in_hand": BlackCamera()}, inference, 2,
                       config, PostProcess())  # fmt: skip
    finally:
        inference.close()
    assert log.stopped_by == "inference" and "non-finite actions (chunk rows [0, 1," in log.error
    assert [kind for kind, _ in arm.commands] == ["hold"] * (log.steps + 1) and arm.stopped


def test_an_inference_process_outlives_no_killed_loop(policy_folder, tmp_path) -> None:
    """SIGKILL never lets the loop's process send the None that ends the inference process: it must see
    its parent gone by itself, and not hold the policy (and a GPU's memory) for ever."""
    script = tmp_path / "loop.py"
    script.write_text(
        "import os, signal, sys\n"
        "from cage.deploy import InferenceProcess\n"
        "if __name__ == '__main__':\n"
        f"    inference = InferenceProcess({str(policy_folder)!r})\n"
        "    print(inference.process.pid, flush=True)\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == -9, done.stderr
    child = int(done.stdout.split()[0])
    deadline = time.monotonic() + 30.0
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.2)
    alive = _alive(child)
    if alive:
        os.kill(child, 9)
    assert not alive, "the inference process kept running after its loop was killed"


def _alive(pid: int) -> bool:
    """Running, not a zombie waiting for a reaper (a container's PID 1 may never reap it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


class SlowInference:
    """A test double: answers each request with a fixed chunk, ``delay_s`` after it was made."""

    def __init__(self, chunk: np.ndarray, delay_s: float) -> None:
        self.chunk, self.delay_s, self.pending = chunk, delay_s, None

    def submit(self, step, obs) -> bool:
        if self.pending is not None:
            return False
        self.pending = (step, time.perf_counter())
        return True

    def poll(self):
        if self.pending is None or time.perf_counter() - self.pending[1] < self.delay_s:
            return []
        step, self.pending = self.pending[0], None
        return [(step, self.chunk, self.delay_s)]


class RecordingArm:
    def __init__(self) -> None:
        self.commands: list[tuple[str, np.ndarray | None]] = []
        self.stopped = False

    def tcp_pose(self):
        return np.array([0.5, 0.0, 0.2, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0])

    def move_to(self, pose):
        self.commands.append(("move", np.array(pose)))

    def hold(self):
        self.commands.append(("hold", None))

    def stop(self):
        self.stopped = True


class StillGripper:
    def width(self):
        return 0.08

    def move_to(self, width):
        pass

    def stop(self):
        pass


class BlackCamera:
    def read(self):
        return np.zeros((8, 8, 3), np.uint8)


class TimedArm(RecordingArm):
    def move_to(self, pose):
        self.commands.append(("move", np.array(pose), time.perf_counter()))


class TimedCamera(BlackCamera):
    def __init__(self) -> None:
        self.reads: list[float] = []

    def read(self):
        self.reads.append(time.perf_counter())
        return super().read()


def test_the_ready_pose_is_streamed_for_its_ticks_at_the_control_rate() -> None:
    """`move_to` returns at once on a real arm: the ready pose is commanded once per tick for ready_ticks
    ticks, and the first observation comes after them, not straight after the first command."""
    arm, camera = TimedArm(), TimedCamera()
    config = DeployConfig(hz=50.0, max_steps=1, ready_ticks=5)
    pose = np.array([[0.5, 0.0, 0.2, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.05]] * 20)
    run_loop(arm, StillGripper(), {"fixed": camera}, SlowInference(pose, 0.0), 1, config, PostProcess())
    ready = [(p, t) for _, p, *t in arm.commands[: config.ready_ticks]]
    assert all(np.allclose(p, config.ready_pose) for p, _ in ready)
    first_command = ready[0][1][0]
    assert camera.reads[0] - first_command >= config.ready_ticks / config.hz - 1e-3


class SynchronousInference:
    """A test double: `predict_action` of a policy in this process, answered at the next poll."""

    def __init__(self, policy) -> None:
        self.policy, self.answer, self.batches = policy, None, []

    def submit(self, step, obs) -> bool:
        self.batches.append(obs)
        self.answer = (step, self.policy.predict_action(obs)[0].numpy(), 0.0)
        return True

    def poll(self):
        answer, self.answer = self.answer, None
        return [answer] if answer is not None else []


def test_a_policy_that_reads_depth_gets_depth_and_calibration_from_the_rig() -> None:
    policy = tiny_rise_lite().eval()
    spec = policy.data_spec
    rig = SimRig("transport", image_size=32)
    inference = SynchronousInference(policy)
    try:
        cameras = {name: rig.cameras[name] for name in spec.cameras}
        config = DeployConfig(max_steps=5, ready_ticks=1, hz=50.0)
        log = run_loop(rig.robot, rig.gripper, cameras, inference, policy.obs_horizon, config,
                       PostProcess(), depth_cameras=spec.depth_cameras)  # fmt: skip
    finally:
        rig.close()
    assert log.error is None and log.steps == 5 and len(log.predictions) >= 1
    batch = inference.batches[0]
    assert batch[K.DEPTH]["fixed"].shape == (1, policy.obs_horizon, 32, 32)
    assert (
        batch[K.DEPTH]["fixed"].dtype == np.float32 and 0.1 < float(np.median(batch[K.DEPTH]["fixed"])) < 3.0
    )
    assert np.allclose(batch[K.INTRINSICS]["fixed"][0], rig.env.camera_params()["fixed"]["intrinsics"])
    with pytest.raises(ValueError, match=r"depth cameras \['side'\] are not among the cameras"):
        run_loop(rig.robot, rig.gripper, cameras, inference, 1, config, PostProcess(), depth_cameras=["side"])


class FailingCamera(BlackCamera):
    def __init__(self, fails_at: int) -> None:
        self.reads, self.fails_at = 0, fails_at

    def read(self):
        self.reads += 1
        if self.reads == self.fails_at:
            raise OSError("camera unplugged")
        return super().read()


class UnstoppableArm(RecordingArm):
    def hold(self):
        raise ConnectionError("link down")


def test_an_error_in_the_loop_holds_and_stops_the_arm_and_the_log_says_why() -> None:
    pose = np.array([[0.5, 0.0, 0.2, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.05]] * 20)
    config = DeployConfig(hz=50.0, max_steps=30, ready_pose=None)
    arm = RecordingArm()
    log = run_loop(arm, StillGripper(), {"fixed": FailingCamera(6)}, SlowInference(pose, 0.0), 1, config,
                   PostProcess())  # fmt: skip
    assert log.stopped_by == "error" and "OSError: camera unplugged" in log.error and log.steps == 5
    assert arm.commands[-1][0] == "hold" and arm.stopped
    # A chunk the ensemble refuses (NaN from a policy outside an `InferenceProcess`) is such an error.
    nan = SlowInference(pose * np.nan, 0.0)
    log = run_loop(arm, StillGripper(), {"fixed": BlackCamera()}, nan, 1, config, PostProcess())
    assert log.stopped_by == "error" and "chunk for step 0 has non-finite values" in log.error
    # Holding fails too: the arm and the gripper are still stopped, and both errors are in the log.
    arm = UnstoppableArm()
    log = run_loop(arm, StillGripper(), {"fixed": FailingCamera(3)}, SlowInference(pose, 0.0), 1, config,
                   PostProcess())  # fmt: skip
    assert arm.stopped and log.stopped_by == "error"
    assert (
        "camera unplugged" in log.error
        and "UnstoppableArm.hold failed: ConnectionError: link down" in log.error
    )


def test_late_predictions_hold_instead_of_replaying_stale_actions_and_poses_are_clipped() -> None:
    pose = np.array([[0.9, 0.0, 0.2, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.05]] * 20)  # x past the box's 0.75
    arm = RecordingArm()
    config = DeployConfig(hz=20.0, inference_interval=4, max_steps=24, deadline_s=0.12, ready_pose=None)
    box = PostProcess(workspace_low=(0.3, -0.3, 0.0), workspace_high=(0.75, 0.3, 0.4))
    log = run_loop(arm, StillGripper(), {"fixed": BlackCamera()}, SlowInference(pose, 0.2), 1, config, box)
    kinds = [kind for kind, _ in arm.commands]
    # Each answer comes 0.2 s (4 ticks) after its request, past the 0.12 s deadline: the arm holds while
    # it waits, then moves to the chunk's pose clipped into the box.
    assert log.late >= 2 and log.holds >= log.late and "move" in kinds and arm.stopped
    moves = [p for kind, p in arm.commands if kind == "move"]
    assert all(np.isclose(p[0], 0.75) for p in moves) and log.clipped == len(moves)
    assert len(log.predictions) >= 2 and log.steps == 24
    # The deadline is measured from request to arrival, and so is what the log keeps beside the latency.
    assert all(p["round_trip_s"] >= 0.2 for p in log.predictions)
    assert log.summary(config)["round_trip_s"]["p50"] >= 0.2
