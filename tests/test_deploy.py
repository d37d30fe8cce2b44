"""The deployment runtime (cage/deploy): the loop drives the simulator at its rate with the policy in its own
process and logs latencies; a killed inference process and late predictions make the arm hold and stop."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from cage.cli import main
from cage.deploy import DeployConfig, InferenceProcess, SimRig, run_loop
from cage.evaluation.control import PostProcess
from tests.test_policy_cage import tiny_cage


@pytest.fixture(scope="module")
def policy_folder(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("deploy") / "policy"
    tiny_cage(obs_horizon=2).save_pretrained(folder)
    return folder


def test_cage_deploy_drives_the_simulator_at_its_rate_and_logs_latency(
    policy_folder, tmp_path, capsys
) -> None:
    code = main(["deploy", "--policy", str(policy_folder), "--robot", "sim", "--task", "transport",
                 "--max_steps", "12", "--config.ready_ticks", "2", "--precision", "bf16-mixed",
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
