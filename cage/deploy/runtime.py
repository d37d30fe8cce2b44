"""The control loop on a robot: a fixed rate, the policy in its own process, and what keeps it safe.

Per tick (10 Hz by default), as the official deployment (``eval.py``) runs it:

1. observe (cameras, TCP, width) and append to the T_o history (initialised by repeating the first frame);
2. every ``inference_interval`` ticks, hand the history to the inference process without waiting for it
   (one request at a time; a tick that finds the previous one still running skips its request);
3. collect any chunk that has arrived into the temporal ensemble, at the tick it was requested for;
4. command the ensembled, post-processed pose (workspace box, minimum z, width threshold) and width.

Safety: while a prediction is outstanding for longer than ``deadline_s``, or no chunk covers the tick,
the arm holds its pose instead of replaying stale actions (counted); a pose outside the workspace box is
clipped (counted); Ctrl-C, or an inference process that dies or fails, holds and then stops the arm and
gripper, and the error is reported. Every prediction's latency and every tick's period go to the log.
"""

from __future__ import annotations

import queue
import time
import traceback
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cage.constants import (
    ENSEMBLE_HORIZON,
    ENSEMBLE_K,
    INFERENCE_INTERVAL,
    READY_POSE,
    READY_WIDTH,
    InferencePrecision,
)
from cage.deploy.hardware import Camera, Gripper, Robot, observe
from cage.evaluation.control import ObservationHistory, PostProcess
from cage.evaluation.ensemble import TemporalEnsemble, check_schedule

MAX_STEPS = 1000  # ticks of a session when nothing else says (the official deployment's max_timestep)


class InferenceError(RuntimeError):
    """The inference process died or failed; the message carries its traceback."""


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

    predictions: list[dict[str, float]] = field(default_factory=list)  # step, latency_s
    periods_s: list[float] = field(default_factory=list)
    holds: int = 0  # ticks the arm held: no chunk yet, or a prediction past its deadline
    late: int = 0  # ticks with a prediction outstanding past the deadline
    skipped_requests: int = 0  # requests not made: the previous prediction was still running
    clipped: int = 0  # commands the workspace box or the minimum z changed
    steps: int = 0
    stopped_by: str = "max_steps"
    error: str | None = None

    def summary(self, config: DeployConfig) -> dict[str, Any]:
        latency = np.array([p["latency_s"] for p in self.predictions] or [np.nan])
        periods = np.array(self.periods_s or [np.nan])
        return {
            "steps": self.steps, "stopped_by": self.stopped_by, "predictions": len(self.predictions),
            "latency_s": {"mean": _f(latency.mean()), "p50": _f(np.median(latency)),
                          "p95": _f(np.percentile(latency, 95)), "max": _f(latency.max())},
            "period_s": {"target": 1.0 / config.hz, "mean": _f(periods.mean()),
                         "jitter_std": _f(periods.std()), "max": _f(periods.max())},
            "holds": self.holds, "late": self.late, "skipped_requests": self.skipped_requests,
            "clipped": self.clipped, "error": self.error,
        }  # fmt: skip

    def to_json(self, config: DeployConfig) -> dict[str, Any]:
        return {"config": asdict(config), "summary": self.summary(config), **asdict(self)}


class InferenceProcess:
    """A policy folder's `predict_action` in a process of its own, fed and read without blocking.

    Args:
        policy_folder: a folder written by ``DiffusionPolicy.save_pretrained``.
        device: torch device of the policy.
        threads: torch threads of the process.
        start_timeout_s: how long loading the policy may take.
        compile_denoiser: run the denoiser compiled (`DiffusionPolicy.compile_denoiser`: CUDA graphs on a
            GPU), compiled while the policy loads (`warm_up`: within ``start_timeout_s``).
        precision: float32 ("32-true") or bf16 autocast ("bf16-mixed": native on GPUs from Ampere on and
            CPUs with AVX-512 BF16 or AMX; `DiffusionPolicy.set_inference_precision`).
    """

    def __init__(
        self,
        policy_folder: str | Path,
        device: str = "cpu",
        threads: int = 1,
        start_timeout_s: float = 300.0,
        compile_denoiser: bool = False,
        precision: InferencePrecision = "32-true",
    ):
        import torch.multiprocessing as mp

        if threads < 1 or start_timeout_s <= 0:
            raise ValueError(f"need threads >= 1 and start_timeout_s > 0, got {threads=} {start_timeout_s=}")
        context = mp.get_context("spawn")  # no fork of a process holding threads, a renderer or CUDA
        self.requests, self.results = context.Queue(maxsize=1), context.Queue()
        self.process = context.Process(
            target=_serve,
            args=(
                str(policy_folder),
                device,
                threads,
                compile_denoiser,
                precision,
                self.requests,
                self.results,
            ),
            daemon=True,
        )
        self.process.start()
        self.busy = False
        kind, *payload = self._first_message(policy_folder, start_timeout_s)
        if kind != "ready":
            self.close()
            raise InferenceError(f"the inference process failed to load {policy_folder}:\n{payload[-1]}")

    def _first_message(self, policy_folder: str | Path, timeout_s: float) -> tuple:
        """ "ready" or "error" from the starting process; waits in short slices so that a process that died
        without a word (killed, out of memory) is told at once, not after the whole timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.results.get(timeout=min(0.5, max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                pass
            if not self.process.is_alive():
                try:  # its last message may have arrived just before it exited
                    return self.results.get(timeout=0.5)
                except queue.Empty:
                    self.close()
                    raise InferenceError(
                        f"the inference process died while loading {policy_folder} "
                        f"(exit code {self.process.exitcode})"
                    ) from None
            if time.monotonic() >= deadline:
                self.close()
                raise InferenceError(f"the inference process did not load {policy_folder} in {timeout_s:g} s")

    def submit(self, step: int, obs: dict[str, Any]) -> bool:
        """Hand over the observation of tick ``step``; False (nothing sent) while a prediction runs."""
        if self.busy:
            return False
        self.requests.put_nowait((step, obs))
        self.busy = True
        return True

    def poll(self) -> list[tuple[int, np.ndarray, float]]:
        """The (step, (T_a, 10) chunk, seconds) that have arrived; raises `InferenceError` if it failed."""
        arrived = []
        while True:
            try:
                kind, *payload = self.results.get_nowait()
            except queue.Empty:
                break
            if kind == "error":
                raise InferenceError(f"the inference process failed at step {payload[0]}:\n{payload[1]}")
            arrived.append(tuple(payload))
            self.busy = False
        if not arrived and not self.process.is_alive():
            raise InferenceError(f"the inference process died (exit code {self.process.exitcode})")
        return arrived

    def close(self) -> None:
        if self.process.is_alive():
            try:
                self.requests.put_nowait(None)
            except queue.Full:
                pass
            self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=5)


def _serve(
    folder: str,
    device: str,
    threads: int,
    compile_denoiser: bool,
    precision: InferencePrecision,
    requests: Any,
    results: Any,
) -> None:
    """The inference process: load the policy, then answer requests until a None arrives."""
    import torch

    try:
        torch.set_num_threads(threads)
        from cage.policies import DiffusionPolicy

        policy = DiffusionPolicy.from_pretrained(folder, map_location=device).eval()
        policy.set_inference_precision(precision)
        if compile_denoiser:
            policy.compile_denoiser()
            warm_up(policy)
    except Exception:  # reported to the loop, which stops
        results.put(("error", -1, traceback.format_exc()))
        return
    results.put(("ready",))
    while (request := requests.get()) is not None:
        step, obs = request
        start = time.perf_counter()
        try:
            chunk = policy.predict_action(obs)[0].detach().cpu().numpy()
        except Exception:
            results.put(("error", step, traceback.format_exc()))
            return
        results.put(("chunk", step, chunk, time.perf_counter() - start))


def warm_up(policy: Any) -> None:
    """One prediction on a `blank_observation`, forgotten afterwards: what compiles at a first call (the
    denoiser of `compile_denoiser`) does so before the loop starts, not while the arm waits for a chunk."""
    from cage.data.observation import blank_observation

    try:
        policy.predict_action(blank_observation(policy.data_spec))
    except Exception as exc:  # only a head start: the first real prediction compiles instead
        warnings.warn(
            f"warming {type(policy).__name__} up failed ({type(exc).__name__}: {exc})", stacklevel=2
        )
    policy.reset()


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
        The log. A KeyboardInterrupt or an `InferenceError` holds and stops the hardware; the log then
        says so (``stopped_by``, ``error``) and the interrupt is not re-raised.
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
                log.predictions.append({"step": requested, "latency_s": float(seconds)})
                if outstanding is not None and outstanding[0] == requested:
                    outstanding = None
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
    finally:
        if log.stopped_by in ("interrupt", "inference"):
            robot.hold()
        robot.stop()
        gripper.stop()
    return log


def format_summary(summary: Mapping[str, Any]) -> str:
    """The session's summary as plain text."""
    latency, period = summary["latency_s"], summary["period_s"]
    lines = [
        f"{summary['steps']} ticks ({summary['stopped_by']}), {summary['predictions']} predictions",
        f"prediction latency: mean {_ms(latency['mean'])}, p95 {_ms(latency['p95'])}, "
        f"max {_ms(latency['max'])}",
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


def _f(value: float) -> float | None:
    return None if not np.isfinite(value) else float(value)
