"""The closed loop against a geometric stand-in for cage.sim that implements docs/sim-contract.md.

`FakeEnv` is a point robot: the TCP moves to every commanded pose (at most 5 cm per tick), a block
is grasped by closing the gripper on it, and dropping it right of y = -0.1 completes the task.
`OraclePolicy` solves it from the environment's state, so stage bookkeeping and the early stop can
be checked exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cage import constants as K
from cage.data.actions import ActionCodec
from cage.evaluation.control import ObservationHistory, PostProcess
from cage.evaluation.rollout import RolloutConfig, rollout, rollout_batch

IDENTITY_6D = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
OPEN, CLOSED = 0.08, 0.0
DROP_ZONE_Y = -0.1
MAX_STEP = 0.05  # m of TCP motion per tick


@dataclass(frozen=True)
class FakeSpec:
    """The fields of cage.sim.TaskSpec, for a transport-like task."""

    name: str = "transport"
    stages: tuple[str, ...] = ("reach", "grasp", "drop")
    objects: tuple[str, ...] = ("block",)
    regions: dict = field(default_factory=lambda: {"block": (0.3, 0.5, 0.05, 0.25)})
    object_radius: dict = field(default_factory=lambda: {"block": 0.03})
    max_steps: int = 80


class FakeEnv:
    """docs/sim-contract.md with geometry instead of physics: the TCP goes straight to its target.

    Pixel (0, 0) of the fixed camera holds the number of steps taken, so a test can tell frames apart.
    """

    def __init__(self, level: object = None, image_size: int = 16, seed: int = 0) -> None:
        self.level, self.image_size = level, image_size
        self.rng = np.random.default_rng(seed)
        self.commands: list[np.ndarray] = []
        self.closed = False

    def reset(self, init: dict | None = None) -> dict:
        xy = init["objects"]["block"]["xy"] if init else self.rng.uniform([0.3, 0.05], [0.5, 0.25])
        self.block = np.array([*xy, 0.02])
        self.pose = np.concatenate([[0.4, 0.0, 0.22], IDENTITY_6D, [OPEN]])
        self.held, self.t = False, 0
        self.reached = dict.fromkeys(FakeSpec.stages, False)
        return self._obs()

    def step(self, action: np.ndarray) -> dict:
        assert action.shape == (10,) and action.dtype == np.float32
        self.commands.append(action)
        move = action[:3] - self.pose[:3]
        move *= min(1.0, MAX_STEP / max(np.linalg.norm(move), 1e-9))  # as cage.sim limits the motion
        self.pose = np.concatenate([self.pose[:3] + move, action[3:]])
        tcp, width = self.pose[:3], self.pose[9]
        if not self.held and np.linalg.norm(tcp - self.block) < 0.02:
            self.reached["reach"] = True
            if width == CLOSED:
                self.held = self.reached["grasp"] = True
        if self.held:
            self.block = tcp.copy()
            if width > 0.03:
                self.held = False
                self.reached["drop"] = bool(self.block[1] < DROP_ZONE_Y)
        self.t += 1
        return self._obs()

    def _obs(self) -> dict:
        fixed = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        fixed[0, 0, 0] = self.t % 256
        in_hand = np.full_like(fixed, 128 if self.held else 0)
        depth_mm = np.full((self.image_size, self.image_size), 10 * self.t, np.uint16)
        return {
            K.IMAGES: {"fixed": fixed, "in_hand": in_hand},
            K.DEPTH: {"fixed": depth_mm},
            K.PROPRIO: self.pose.astype(np.float32),
        }

    def camera_params(self) -> dict:
        intrinsics = np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
        return {"fixed": {"intrinsics": intrinsics, "extrinsics": np.eye(4)}}

    def stages(self) -> dict[str, bool]:
        return dict(self.reached)

    def task_info(self) -> dict:
        return {"block_height": float(self.block[2]), "held": self.held}

    @property
    def success(self) -> bool:
        return all(self.reached.values())

    def close(self) -> None:
        self.closed = True


class OraclePolicy:
    """Reads the fake environments' state and predicts each one's next sub-goal as a constant chunk.

    Batch rows are the environments whose episode is still running, in order (as `rollout_batch`
    stacks them).
    """

    cameras = ("fixed", "in_hand")
    obs_horizon, action_horizon = 2, 16

    def __init__(self, *envs: FakeEnv) -> None:
        self.envs = envs
        self.batch_sizes: list[int] = []

    def predict_action(self, obs: dict) -> torch.Tensor:
        running = [env for env in self.envs if not env.success]
        assert len(running) == len(obs[K.PROPRIO])
        self.batch_sizes.append(len(running))
        return torch.from_numpy(np.stack([self._chunk(env) for env in running]))

    def _chunk(self, env: FakeEnv) -> np.ndarray:
        if not env.held:
            at_block = np.linalg.norm(env.pose[:3] - env.block) < 0.02
            target, width = env.block, CLOSED if at_block else OPEN
        else:
            target = np.array([0.4, -0.2, 0.1])
            width = OPEN if env.block[1] < -0.15 else CLOSED
        return np.tile(np.concatenate([target, IDENTITY_6D, [width]]), (self.action_horizon, 1))


class RecordingPolicy:
    """Holds the current pose and keeps every observation batch it is given."""

    cameras = ("fixed", "in_hand")
    obs_horizon, action_horizon = 4, 20

    def __init__(self, value: float = 0.0) -> None:
        self.batches: list[dict] = []
        self.value = value

    def predict_action(self, obs: dict) -> torch.Tensor:
        self.batches.append(obs)
        chunk = np.repeat(obs[K.PROPRIO][:, -1:], self.action_horizon, axis=1)  # (1, T_a, 10)
        return torch.from_numpy(chunk) + self.value


def test_oracle_reaches_every_stage_in_order_and_the_episode_stops_at_success() -> None:
    env = FakeEnv()
    position = {"objects": {"block": {"xy": [0.35, 0.2], "yaw": 0.0}}}
    record, frames = rollout(OraclePolicy(env), env, RolloutConfig(max_steps=80), position, record_video=True)
    assert record.success and record.stages == {"reach": True, "grasp": True, "drop": True}
    assert 0 < record.first_reached["reach"] < record.first_reached["grasp"] < record.first_reached["drop"]
    assert record.steps == record.first_reached["drop"] == len(env.commands) < 80
    assert record.predictions == -(-record.steps // 4)
    assert record.position == position and record.task_info["held"] is False
    assert [f.step for f in frames[:-1]] == list(range(0, record.steps, 2)) and frames[
        -1
    ].step == record.steps
    assert set(frames[0].images) == {"fixed", "in_hand"}


def test_a_batch_of_episodes_runs_each_as_alone_and_finished_ones_leave_the_batch() -> None:
    positions = [{"objects": {"block": {"xy": xy, "yaw": 0.0}}} for xy in ([0.35, 0.2], [0.45, 0.05])]
    config = RolloutConfig(max_steps=80)
    alone = []
    for position in positions:
        env = FakeEnv()
        alone.append(rollout(OraclePolicy(env), env, config, position)[0])
    envs = [FakeEnv(), FakeEnv()]
    policy, progress = OraclePolicy(*envs), []
    together, _ = rollout_batch(policy, envs, config, positions, [0, 1], progress=progress.append)

    assert [r.trial for r in together] == [0, 1]
    for a, b in zip(alone, together, strict=True):
        assert (a.steps, a.first_reached, a.stages) == (b.steps, b.first_reached, b.stages) and b.success
    assert alone[0].steps != alone[1].steps  # so one episode ran on alone for a while
    assert sorted(policy.batch_sizes, reverse=True) == policy.batch_sizes and policy.batch_sizes[-1] == 1
    assert sum(progress) == pytest.approx(2.0)  # a progress bar in trials ends at the number of trials


def test_history_starts_as_the_first_frame_repeated_and_inference_runs_every_interval() -> None:
    env, policy = FakeEnv(), RecordingPolicy()
    record, frames = rollout(policy, env, RolloutConfig(max_steps=10, inference_interval=4))
    assert not record.success and record.steps == 10 and frames == []
    assert len(policy.batches) == record.predictions == 3  # steps 0, 4, 8
    steps_seen = [b[K.IMAGES]["fixed"][0, :, 0, 0, 0].tolist() for b in policy.batches]
    assert steps_seen == [[0, 0, 0, 0], [1, 2, 3, 4], [5, 6, 7, 8]]
    batch = policy.batches[0]
    assert batch[K.IMAGES]["in_hand"].shape == (1, 4, 16, 16, 3) and batch[K.PROPRIO].shape == (1, 4, 10)


class SamplingPolicy(RecordingPolicy):
    """Draws from torch's global generator at every prediction, as a diffusion policy's noise does."""

    def predict_action(self, obs: dict) -> torch.Tensor:
        self.draws = [*getattr(self, "draws", []), torch.rand(1).item()]
        return super().predict_action(obs)


def test_trials_are_seeded_and_leave_the_callers_random_numbers_as_they_were() -> None:
    """`ClosedLoopSuccess` rolls out inside a fit: its trials must not reset the fit's noise and dropout."""
    draws = []
    for caller_seed in (1, 2):
        torch.manual_seed(caller_seed)
        expected = torch.rand(4)
        torch.manual_seed(caller_seed)
        policy = SamplingPolicy()
        rollout(policy, FakeEnv(), RolloutConfig(max_steps=8, inference_interval=4), seed=5)
        assert torch.equal(torch.rand(4), expected)
        draws.append(policy.draws)
    assert draws[0] == draws[1] and len(draws[0]) == 2  # the trials' own seed, whatever the caller's state


def test_depth_and_calibration_reach_the_policies_that_read_them() -> None:
    rgbd = RecordingPolicy()
    rgbd.data_spec = SimpleNamespace(depth_cameras=("fixed",), action_frame="fixed")  # as RISE-lite's
    rollout(rgbd, FakeEnv(), RolloutConfig(max_steps=5))
    batch = rgbd.batches[1]  # at step 4: the observations after steps 1..4
    assert batch[K.DEPTH]["fixed"].shape == (1, 4, 16, 16)
    np.testing.assert_allclose(batch[K.DEPTH]["fixed"][0, :, 0, 0], [0.01, 0.02, 0.03, 0.04])  # mm -> m
    assert batch[K.INTRINSICS]["fixed"].shape == (1, 3, 3) and batch[K.EXTRINSICS]["fixed"].shape == (1, 4, 4)
    rgb = RecordingPolicy()
    rollout(rgb, FakeEnv(), RolloutConfig(max_steps=1))
    assert set(rgb.batches[0]) == {K.IMAGES, K.PROPRIO}


def test_post_processing_clips_to_the_workspace_and_snaps_small_widths_shut() -> None:
    post = PostProcess(workspace_low=(0.1, -0.3, 0.0), workspace_high=(0.7, 0.3, 0.4))
    action = post(np.array([0.9, -0.5, -0.1, *IDENTITY_6D, 0.004]))
    np.testing.assert_allclose(action[:3], [0.7, -0.3, 0.002])
    assert action[9] == 0.0 and post(np.array([0.4, 0, 0.1, *IDENTITY_6D, 0.006]))[9] == pytest.approx(0.006)
    # The box a policy was normalized in, read from its action codec.
    policy = SimpleNamespace(action_codec=ActionCodec("relative", (0.2, -0.4, 0.0), (0.8, 0.4, 0.5)))
    assert PostProcess.for_policy(policy).workspace_high == pytest.approx((0.8, 0.4, 0.5))
    assert PostProcess.for_policy(RecordingPolicy()) == PostProcess()


def test_bad_policy_output_and_missing_cameras_raise_clearly() -> None:
    with pytest.raises(FloatingPointError, match="non-finite"):
        rollout(RecordingPolicy(value=float("nan")), FakeEnv(), RolloutConfig(max_steps=5))
    blind = RecordingPolicy()
    blind.cameras = ("fixed", "wrist")
    with pytest.raises(KeyError, match="'wrist'"):
        rollout(blind, FakeEnv(), RolloutConfig(max_steps=5))
    with pytest.raises(ValueError, match="inference_interval"):
        RolloutConfig(max_steps=5, inference_interval=13)


def test_history_keeps_copies_of_reused_buffers() -> None:
    buffer = np.zeros((4, 4, 3), np.uint8)
    history = ObservationHistory(("fixed",), horizon=2)
    history.reset({K.IMAGES: {"fixed": buffer}, K.PROPRIO: np.zeros(10)})
    buffer[:] = 255  # a renderer that draws into the same array
    history.push({K.IMAGES: {"fixed": buffer}, K.PROPRIO: np.ones(10)})
    frames = history.batch()[K.IMAGES]["fixed"][0]
    assert frames[0].max() == 0 and frames[1].min() == 255


class CameraFramePolicy(RecordingPolicy):
    """RISE-lite's layout: its codec's box in the fixed camera's frame; it commands x = 0.7 m."""

    data_spec = SimpleNamespace(depth_cameras=(), action_frame="fixed")
    action_codec = ActionCodec("absolute", (-0.5, -0.5, 0.0), (0.5, 0.5, 1.0))  # RISE's TRANS_MIN/MAX
    data_manifest = {
        "stats": {
            "proprio": {"min": [0.32, -0.25, 0.02] + [0.0] * 7, "max": [0.74, 0.27, 0.30] + [0.08] * 7},
            "action": {"min": [0.33, -0.24, 0.01] + [0.0] * 7, "max": [0.73, 0.26, 0.31] + [0.08] * 7},
        }
    }

    def predict_action(self, obs: dict) -> torch.Tensor:
        chunk = torch.from_numpy(np.repeat(obs[K.PROPRIO][:, -1:], self.action_horizon, axis=1)).clone()
        chunk[..., 0] = 0.7
        return chunk


def test_a_camera_frame_policy_is_clipped_to_the_robot_frame_box_of_its_data() -> None:
    env = FakeEnv()
    rollout(CameraFramePolicy(), env, RolloutConfig(max_steps=3))
    # The camera-frame box would cap robot x at 0.5 (the bug); the data's box reaches 0.74 + 0.05.
    assert [round(float(c[0]), 4) for c in env.commands] == [0.7, 0.7, 0.7]
    post = PostProcess.for_policy(CameraFramePolicy())
    assert post.workspace_low == pytest.approx((0.27, -0.30, -0.04)) and post.workspace_high == pytest.approx(
        (0.79, 0.32, 0.36)
    )
    assert post(np.array([0.9, 0.0, 0.1, *IDENTITY_6D, 0.05]))[0] == pytest.approx(0.79)
