"""One closed-loop episode: observe, predict every few steps, ensemble, post-process, act.

The loop follows the official CAGE deployment (``eval.py``), run synchronously: the simulator waits
for the policy, so the rollout measures the policy, not the speed of the machine it runs on.

Per control step t (10 Hz):

1. append the newest observation to the history of T_o frames (at t = 0 the history is the first
   frame repeated T_o times, as the official code initialises it);
2. every ``inference_interval`` steps, predict a chunk of T_a poses and keep its first
   ``ensemble_horizon`` steps;
3. the temporal ensemble of all chunks covering t gives the command, which is post-processed
   (`PostProcess`) and sent with ``env.step``;
4. the episode ends when every stage is reached or after ``max_steps`` steps.

`rollout_batch` runs several episodes in lockstep, each in its own environment, and stacks their
observations into one ``predict_action`` call per prediction step; `rollout` is a batch of one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from cage.constants import ENSEMBLE_HORIZON, ENSEMBLE_K, INFERENCE_INTERVAL, PROPRIO
from cage.evaluation.control import ObservationHistory, Policy, PostProcess, stack
from cage.evaluation.ensemble import TemporalEnsemble, check_schedule
from cage.evaluation.records import Trajectory, TrialRecord, VideoFrame


class Env(Protocol):
    """The part of ``cage.sim.TabletopEnv`` a rollout drives (see docs/sim-contract.md)."""

    success: bool

    def reset(self, init: dict[str, Any] | None = None) -> dict[str, Any]: ...
    def step(self, action: np.ndarray) -> dict[str, Any]: ...
    def stages(self) -> dict[str, bool]: ...
    def task_info(self) -> dict[str, Any]: ...
    def camera_params(self) -> dict[str, dict[str, np.ndarray]]: ...


@dataclass(frozen=True)
class RolloutConfig:
    """How the closed loop runs (defaults: the official evaluation, ``eval.py`` + ``eval-cage.yaml``).

    Args:
        max_steps: control steps before the episode is cut (the task's ``max_steps``).
        inference_interval: control steps between two predictions.
        ensemble_horizon: leading steps of each predicted chunk that enter the ensemble.
        ensemble_k: ensemble coefficients (translation, rotation, width).
        video_stride: keep every n-th frame for the video (2: 5 frames per simulated second).
    """

    max_steps: int
    inference_interval: int = INFERENCE_INTERVAL
    ensemble_horizon: int = ENSEMBLE_HORIZON
    ensemble_k: tuple[float | None, float | None, float | None] = ENSEMBLE_K
    video_stride: int = 2

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps=}")
        check_schedule(self.inference_interval, self.ensemble_horizon)
        TemporalEnsemble(self.ensemble_horizon, self.ensemble_k)  # refuses bad coefficients before a trial
        if self.video_stride < 1:
            raise ValueError(f"video_stride must be >= 1, got {self.video_stride=}")


def rollout(
    policy: Policy,
    env: Env,
    config: RolloutConfig,
    position: dict[str, Any] | None = None,
    trial: int = 0,
    seed: int = 0,
    postprocess: PostProcess | None = None,
    record_video: bool = False,
) -> tuple[TrialRecord, list[VideoFrame]]:
    """Run one episode of ``policy`` in ``env`` (`rollout_batch` with a batch of one).

    Args:
        policy: the policy (its ``predict_action`` returns (1, T_a, 10) absolute poses).
        env: the environment, already built for the level.
        config: loop settings.
        position: initial object poses for ``env.reset`` (None: the environment draws them).
        trial: index recorded with the result.
        seed: seeds torch's global generator before the episode (the policy's sampling noise).
        postprocess: command post-processing (default: `PostProcess.for_policy`).
        record_video: keep every ``config.video_stride``-th observation's images.

    Returns:
        The trial's record and the kept frames (the last observation included).
    """
    records, frames = rollout_batch(
        policy, [env], config, [position], [trial], seed, postprocess, [record_video]
    )
    return records[0], frames[0]


def rollout_batch(
    policy: Policy,
    envs: Sequence[Env],
    config: RolloutConfig,
    positions: Sequence[dict[str, Any] | None],
    trials: Sequence[int],
    seed: int = 0,
    postprocess: PostProcess | None = None,
    record_video: Sequence[bool] | None = None,
    progress: Callable[[float], None] | None = None,
) -> tuple[list[TrialRecord], list[list[VideoFrame]]]:
    """Run several episodes in lockstep, one environment each, batching their policy calls.

    Each episode's loop is exactly that of a single rollout; only the ``predict_action`` calls of the
    episodes still running are stacked into one batch. Episodes that succeed leave the batch. (With
    the CPU preset on 2 cores, one call for 15 trials took about as long as 3 calls for one.)

    Args:
        policy: the policy; ``predict_action`` gets (B, T_o, ...) batches and returns (B, T_a, 10).
        envs: one environment per episode.
        config: loop settings.
        positions: initial object poses per episode (None: the environment draws them).
        trials: trial index per episode, recorded with its result.
        seed: seeds torch's global generator once, before the episodes start; the sampling noise of
            a trial therefore depends on (seed, the batch it runs in). The generator's state from before
            is back when the call returns.
        postprocess: command post-processing (default: `PostProcess.for_policy`).
        record_video: per episode, keep every ``config.video_stride``-th observation's images.
        progress: called with the fraction of one trial done, for a progress bar in trials.

    Returns:
        The records and the kept frames (the last observation included), one per episode.
    """
    if not len(envs) == len(positions) == len(trials):
        raise ValueError(
            f"need one position and trial per env, got {len(envs)}, {len(positions)}, {len(trials)}"
        )
    postprocess = postprocess or PostProcess.for_policy(policy)
    horizon = min(config.ensemble_horizon, policy.action_horizon)
    if config.inference_interval > horizon:
        raise ValueError(
            f"inference_interval {config.inference_interval} exceeds the {horizon} ensembled steps"
        )
    record_video = record_video or [False] * len(envs)
    if hasattr(policy, "reset"):  # new episodes: nothing of earlier predictions is kept (token cache)
        policy.reset()
    # The caller's random numbers (a fit's, for `ClosedLoopSuccess`) go on after the trials as if they had
    # not run: the seed below is the trials' own.
    with torch.random.fork_rng(devices=_cuda_devices(policy)):
        torch.manual_seed(seed)
        episodes = [
            _Episode(env, policy, config, horizon, TrialRecord(trial, seed, position), video)
            for env, position, trial, video in zip(envs, positions, trials, record_video, strict=True)
        ]
        _run_in_lockstep(episodes, policy, config, postprocess, progress)
    return [e.finish() for e in episodes], [e.frames for e in episodes]


def _run_in_lockstep(
    episodes: list[_Episode],
    policy: Policy,
    config: RolloutConfig,
    postprocess: PostProcess,
    progress: Callable[[float], None] | None,
) -> None:
    """Step every running episode once per control step, with one ``predict_action`` call for all."""
    step_share = 1.0 / config.max_steps
    for step in range(config.max_steps):
        running = [e for e in episodes if not e.done]
        if not running:
            break
        for episode in running:
            episode.observe(step)
        if step % config.inference_interval == 0:
            tic = time.perf_counter()
            with torch.inference_mode():
                chunks = torch.as_tensor(policy.predict_action(stack([e.history.batch() for e in running])))
            share = (time.perf_counter() - tic) / len(running)
            for episode, chunk in zip(running, chunks, strict=True):  # (T_a, 10) each
                episode.add_chunk(step, chunk, share)
        for episode in running:
            episode.act(step, postprocess)
            if progress is not None:
                progress(step_share * (config.max_steps - step) if episode.done else step_share)


class _Episode:
    """The state of one running episode: its environment, observation history and ensemble."""

    def __init__(
        self, env: Env, policy: Policy, config: RolloutConfig, horizon: int, record: TrialRecord, video: bool
    ) -> None:
        self.env, self.config, self.record, self.video = env, config, record, video
        self.ensemble = TemporalEnsemble(horizon, config.ensemble_k, max_steps=config.max_steps)
        spec = getattr(policy, "data_spec", None)
        depth_cameras = tuple(getattr(spec, "depth_cameras", ()))
        self.history = ObservationHistory(policy.cameras, policy.obs_horizon, depth_cameras)
        self.frames: list[VideoFrame] = []
        tic = time.perf_counter()
        self.obs = env.reset(init=record.position)
        record.env_s += time.perf_counter() - tic
        # The environment's own calibration, as a real deployment would calibrate the camera it uses
        # (after a camera shift too); only for policies that read depth or act in a camera's frame.
        needs_calibration = depth_cameras or getattr(spec, "action_frame", None) is not None
        self.history.reset(self.obs, env.camera_params() if needs_calibration else None)
        record.first_reached = dict.fromkeys(env.stages())
        self.poses = [np.array(self.obs[PROPRIO], dtype=np.float32)]
        self.commands: list[np.ndarray] = []
        self.done = False

    def observe(self, step: int) -> None:
        """Step 1 of the loop: the newest observation enters the history (and the video)."""
        if step > 0:
            self.history.push(self.obs)
        if self.video and step % self.config.video_stride == 0:
            self.frames.append(VideoFrame.of(step, self.obs))

    def add_chunk(self, step: int, chunk: torch.Tensor, inference_s: float) -> None:
        """Step 2: a predicted (T_a, 10) chunk enters the ensemble."""
        if not torch.isfinite(chunk).all():
            raise FloatingPointError(
                f"trial {self.record.trial}: the policy predicted non-finite poses at {step=}"
            )
        self.ensemble.add(step, chunk)
        self.record.predictions += 1
        self.record.inference_s += inference_s

    def act(self, step: int, postprocess: PostProcess) -> None:
        """Steps 3 and 4: send the ensembled command, book the stages, stop on success."""
        command = postprocess(self.ensemble.action(step))
        tic = time.perf_counter()
        self.obs = self.env.step(command)
        self.record.env_s += time.perf_counter() - tic
        self.commands.append(command)
        self.poses.append(np.array(self.obs[PROPRIO], dtype=np.float32))
        self.record.steps = step + 1
        for stage, reached in self.env.stages().items():
            if reached and self.record.first_reached.get(stage) is None:
                self.record.first_reached[stage] = step + 1
        self.done = bool(self.env.success) or self.record.steps == self.config.max_steps

    def finish(self) -> TrialRecord:
        if self.video:
            self.frames.append(VideoFrame.of(self.record.steps, self.obs))
        self.record.stages = dict(self.env.stages())
        self.record.task_info = dict(self.env.task_info())
        self.record.success = bool(self.env.success)
        commands = np.stack(self.commands) if self.commands else np.zeros((0, self.poses[0].size), np.float32)
        self.record.trajectory = Trajectory(np.stack(self.poses), commands)
        return self.record


def _cuda_devices(policy: Policy) -> list[int]:
    """The CUDA device ``policy`` samples its noise on, whose generator `torch.manual_seed` seeds too."""
    device = getattr(policy, "device", None)
    if isinstance(device, torch.device) and device.type == "cuda":
        return [torch.cuda.current_device() if device.index is None else device.index]
    return []
