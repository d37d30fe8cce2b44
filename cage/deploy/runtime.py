"""The control loop on a robot: a fixed rate, the policy in its own process, and what keeps it safe.

Per tick (10 Hz by default), as the official deployment (``eval.py``) runs it:

1. observe (cameras, TCP, width) and append to the T_o history (initialised by repeating the first frame);
2. every ``inference_interval`` ticks, hand the history to the inference process without waiting for it
   (one request at a time; a tick that finds the previous one still running skips its request);
3. collect any chunk that has arrived into the temporal ensemble, at the tick it was requested for;
4. command the ensembled, post-processed pose (workspace box, minimum z, width threshold) and width.

Safety: while a prediction is outstanding for longer than ``deadline_s``, or no chunk covers the tick,
the arm holds its pose instead of replaying stale actions (counted); a pose outside the workspace box is
clipped (counted); Ctrl-C, an inference process that dies, fails or predicts a non-finite chunk, and any
other error of the loop (a camera, the arm) hold and then stop the arm and gripper, and the error is
reported. The inference process ends by itself when the loop's process dies. Every prediction's latency
(in the inference process, and from request to arrival) and every tick's period go to the log.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cage.constants import (
    ENSEMBLE_HORIZON,
    ENSEMBLE_K,
    INFERENCE_INTERVAL,
    READY_POSE,
    READY_WIDTH,
)
from cage.deploy.hardware import Camera, Gripper, Robot, observe
from cage.deploy.inference_process import InferenceError
from cage.evaluation.control import ObservationHistory, PostProcess
from cage.evaluation.ensemble import TemporalEnsemble, check_schedule

MAX_STEPS = 1000  # ticks of a session when nothing else says (the official deployment's max_timestep)


@dataclass(frozen=True)
class DeployConfig:
    """How the loop runs (defaults: the official deployment, ``eval.py``).

    Args:
        hz: control rate.
        inference_interval: ticks between two prediction requests.
        ensemble_horizon: leading steps of each chunk that enter the temporal ensemble.
        ensemble_k: ensemble coefficients (translation, rotation, width).
        max_steps: ticks before the session ends; None: `MAX_STEPS` (the official deployment's
            ``max_timestep``), or on the simulated rig (`deploy_sim`) the task's.
        deadline_s: a prediction outstanding for longer holds the arm (the official budget at 10 Hz and a
            prediction every 4 ticks: 0.4 s).
        ready_pose: (9,) pose the arm moves to before the first observation (official: xyz (0.4, 0, 0.22),
            the tool pointing down), or None to start where it is.
        ready_width: the gripper's opening there, metres.
        ready_ticks: ticks spent commanding the ready pose.
    """

    hz: float = 10.0
    inference_interval: int = INFERENCE_INTERVAL
    ensemble_horizon: int = ENSEMBLE_HORIZON
    ensemble_k: tuple[float | None, float | None, float | None] = ENSEMBLE_K
    max_steps: int | None = None
    deadline_s: float = 0.4
    ready_pose: tuple[float, ...] | None = READY_POSE
    ready_width: float = READY_WIDTH
    ready_ticks: int = 10

    def __post_init__(self) -> None:
        if not (self.hz > 0 and self.deadline_s > 0 and (self.max_steps is None or self.max_steps >= 1)):
            raise ValueError(f"need hz > 0, deadline_s > 0, max_steps >= 1 (or None): got {self}")
        if self.ready_ticks < 0:
            raise ValueError(f"need ready_ticks >= 0, got {self.ready_ticks=}")
        check_schedule(self.inference_interval, self.ensemble_horizon)


@dataclass
class DeployLog:
    """What a session did and how long it took; `summary` is what is printed at the end."""

    # step, latency_s (predict_action in the inference process), round_trip_s (request to arrival, what
    # the deadline is measured on: the queue's transfers included)
    predictions: list[dict[str, float]] = field(default_factory=list)
    periods_s: list[float] = field(default_factory=list)
    holds: int = 0  # ticks the arm held: no chunk yet, or a prediction past its deadline
    late: int = 0  # ticks with a prediction outstanding past the deadline
    skipped_requests: int = 0  # requests not made: the previous prediction was still running
    clipped: int = 0  # commands the workspace box or the minimum z changed
    steps: int = 0
    stopped_by: str = "max_steps"
    error: str | None = None

    def summary(self, config: DeployConfig) -> dict[str, Any]:
        periods = np.array(self.periods_s or [np.nan])
        return {
            "steps": self.steps, "stopped_by": self.stopped_by, "predictions": len(self.predictions),
            "latency_s": _spread([p["latency_s"] for p in self.predictions]),
            "round_trip_s": _spread([p["round_trip_s"] for p in self.predictions if "round_trip_s" in p]),
            "period_s": {"target": 1.0 / config.hz, "mean": _f(periods.mean()),
                         "jitter_std": _f(periods.std()), "max": _f(periods.max())},
            "holds": self.holds, "late": self.late, "skipped_requests": self.skipped_requests,
            "clipped": self.clipped, "error": self.error,
        }  # fmt: skip

    def to_json(self, config: DeployConfig) -> dict[str, Any]:
        return {"config": asdict(config), "summary": self.summary(config), **asdict(self)}


def run_loop(
    robot: Robot,
    gripper: Gripper,
    cameras: Mapping[str, Camera],
    inference: Any,
    obs_horizon: int,
    config: DeployConfig,
    postprocess: PostProcess,
    done: Callable[[], bool] | None = None,
    on_tick: Callable[[int], None] | None = None,
    depth_cameras: Sequence[str] = (),
) -> DeployLog:
    """Drive the robot with the policy behind ``inference`` until ``done()``, ``max_steps`` or a stop.

    Args:
        robot, gripper, cameras: the hardware (`cage.deploy.hardware`); cameras named as the policy's.
        inference: an `InferenceProcess` (or anything with its ``submit`` and ``poll``).
        obs_horizon: the policy's T_o.
        config: the loop's settings.
        postprocess: what is done to a command before it is sent (`PostProcess.for_policy`).
        done: ends the session early when it returns True (the simulator: every stage reached).
        on_tick: called with the step at the end of every tick.
        depth_cameras: the cameras whose depth the policy reads (``data_spec.depth_cameras``), each a
            `DepthCamera`: its depth and calibration are served with every observation.

    Returns:
        The log. A KeyboardInterrupt, an `InferenceError` or any other error of the loop holds and stops
        the hardware; the log then says so (``stopped_by``: "interrupt", "inference" or "error", and
        ``error``) and nothing is re-raised, so that the caller can still write the log.
    """
    log = DeployLog()
    period = 1.0 / config.hz
    missing = [name for name in depth_cameras if name not in cameras]
    if missing:
        raise ValueError(f"depth cameras {missing} are not among the cameras {sorted(cameras)}")
    history = ObservationHistory(list(cameras), obs_horizon, depth_cameras)
    ensemble = TemporalEnsemble(config.ensemble_horizon, config.ensemble_k)
    outstanding: tuple[int, float] | None = None  # (step, when) of the request in flight
    try:
        if config.ready_pose is not None:
            # A target streamed at the control rate for ready_ticks ticks: move_to returns at once, and the
            # arm needs the time to get there before the first observation is taken.
            ready, next_tick = np.asarray(config.ready_pose, dtype=np.float64), time.perf_counter()
            for _ in range(config.ready_ticks):
                gripper.move_to(config.ready_width)
                robot.move_to(ready)
                next_tick += period
                time.sleep(max(0.0, next_tick - time.perf_counter()))
        calibration = {name: cameras[name].calibration() for name in depth_cameras}  # fixed for the session
        history.reset(observe(robot, gripper, cameras, depth_cameras), calibration or None)
        next_tick = time.perf_counter()
        last_tick = None
        for step in range(config.max_steps or MAX_STEPS):
            if step:
                history.push(observe(robot, gripper, cameras, depth_cameras))
            if step % config.inference_interval == 0:
                if inference.submit(step, history.batch()):
                    outstanding = (step, time.perf_counter())
                else:
                    log.skipped_requests += 1
            for requested, chunk, seconds in inference.poll():
                ensemble.add(requested, chunk)
                record = {"step": requested, "latency_s": float(seconds)}
                if outstanding is not None and outstanding[0] == requested:
                    record["round_trip_s"] = time.perf_counter() - outstanding[1]
                    outstanding = None
                log.predictions.append(record)
            late = outstanding is not None and time.perf_counter() - outstanding[1] > config.deadline_s
            log.late += late
            try:
                command = None if late else ensemble.action(step)
            except LookupError:  # no chunk yet (or none covers this tick)
                command = None
            if command is None:
                log.holds += 1
                robot.hold()
            else:
                safe = postprocess(command)
                log.clipped += bool(np.any(safe[:3] != command[:3]))
                gripper.move_to(float(safe[9]))
                robot.move_to(safe[:9])
            log.steps = step + 1
            if on_tick is not None:
                on_tick(step)
            if done is not None and done():
                log.stopped_by = "done"
                break
            next_tick += period
            time.sleep(max(0.0, next_tick - time.perf_counter()))
            now = time.perf_counter()
            if last_tick is not None:
                log.periods_s.append(now - last_tick)
            last_tick = now
            next_tick = max(next_tick, now)  # after an overrun, a full period again: no burst to catch up
    except KeyboardInterrupt:
        log.stopped_by, log.error = "interrupt", "stopped by Ctrl-C"
    except InferenceError as error:
        log.stopped_by, log.error = "inference", str(error)
    except Exception:  # a camera, the arm, a chunk the ensemble refuses: the arm must still hold and stop
        log.stopped_by, log.error = "error", traceback.format_exc()
    finally:
        _halt(robot, gripper, log)
    return log


def _halt(robot: Robot, gripper: Gripper, log: DeployLog) -> None:
    """Hold (after an interruption or an error), then stop the arm and the gripper: each is tried whatever
    the one before it did, and what failed is added to the log's error instead of hiding the first one."""
    held = log.stopped_by in ("interrupt", "inference", "error")
    steps = [robot.hold] * held + [robot.stop, gripper.stop]
    failed = []
    for halt in steps:
        try:
            halt()
        except BaseException as exc:  # a second Ctrl-C included: the next step must still run
            failed.append(f"{halt.__qualname__} failed: {type(exc).__name__}: {exc}")
    if failed:
        log.error = "; ".join([log.error or "stopping the hardware failed", *failed])
        log.stopped_by = log.stopped_by if log.stopped_by in ("interrupt", "inference") else "error"


def format_summary(summary: Mapping[str, Any]) -> str:
    """The session's summary as plain text."""
    latency, period = summary["latency_s"], summary["period_s"]
    round_trip = summary["round_trip_s"]
    lines = [
        f"{summary['steps']} ticks ({summary['stopped_by']}), {summary['predictions']} predictions",
        f"prediction latency: mean {_ms(latency['mean'])}, p95 {_ms(latency['p95'])}, "
        f"max {_ms(latency['max'])}; request to arrival p95 {_ms(round_trip['p95'])}",
        f"loop period: {_ms(period['mean'])} (target {_ms(period['target'])}), "
        f"jitter {_ms(period['jitter_std'])}, max {_ms(period['max'])}",
        f"holds {summary['holds']} (late predictions {summary['late']}), skipped requests "
        f"{summary['skipped_requests']}, clipped poses {summary['clipped']}",
    ]
    if summary["error"]:
        lines.append(f"stopped: {summary['error']}")
    return "\n".join(lines)


def _ms(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{seconds * 1000:.1f} ms"


def _spread(seconds: Sequence[float]) -> dict[str, float | None]:
    values = np.array(seconds or [np.nan])
    return {"mean": _f(values.mean()), "p50": _f(np.median(values)), "p95": _f(np.percentile(values, 95)),
            "max": _f(values.max())}  # fmt: skip


def _f(value: float) -> float | None:
    return None if not np.isfinite(value) else float(value)
