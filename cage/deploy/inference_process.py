"""The policy in a process of its own: `InferenceProcess` feeds it observations and reads its chunks
without blocking the control loop (`cage.deploy.runtime`); a failure comes back as an `InferenceError`."""

from __future__ import annotations

import queue
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from cage.constants import InferencePrecision


class InferenceError(RuntimeError):
    """The inference process died or failed; the message carries its traceback."""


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
    while (request := _next_request(requests)) is not None:
        step, obs = request
        start = time.perf_counter()
        try:
            chunk = policy.predict_action(obs)[0].detach().cpu().numpy()
        except Exception:
            results.put(("error", step, traceback.format_exc()))
            return
        if not np.isfinite(chunk).all():  # a policy that predicts NaN once cannot be trusted with the arm
            rows = sorted({int(i) for i in np.argwhere(~np.isfinite(chunk))[:, 0]})
            results.put(("error", step, f"the policy predicted non-finite actions (chunk rows {rows})"))
            return
        results.put(("chunk", step, chunk, time.perf_counter() - start))


def _next_request(requests: Any) -> Any:
    """The next request, or None once the loop's process is gone: a process killed hard (SIGKILL, out of
    memory) never sends the None, and this one would otherwise hold the policy and its GPU memory."""
    import multiprocessing

    parent = multiprocessing.parent_process()
    while True:
        try:
            return requests.get(timeout=1.0)
        except queue.Empty:
            if parent is not None and not parent.is_alive():
                return None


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
