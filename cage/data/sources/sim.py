"""Demonstrations from the simulator: scripted experts in the L0 training scene, written as shards.

``cage data generate --task transport --episodes 50 --out DIR [--workers 2]`` runs the task's expert
from random initial states (candidate seeds ``seed, seed + 1, ...``), keeps the successful episodes only
and writes them with `cage.data.shards.write_shards`. Each episode holds both cameras' frames, the fixed
camera's depth, intrinsics and extrinsics, the measured TCP pose + width (proprio) and the commanded
target pose + width (action) at every 10 Hz tick. The kept episodes are the first successful seeds in
order, so a set is the same whatever the number of workers.
"""

from __future__ import annotations

import collections
import itertools
import multiprocessing
import multiprocessing.util
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cage.constants import SIM_GENERATOR
from cage.data.episode import Episode
from cage.sim import CAMERAS, TASKS, TabletopEnv
from cage.sim.experts import EXPERTS, seeded_rollout
from cage.sim.physics import CONTROL_HZ
from cage.utils import progress_bar

TRAINING_LEVEL = "L0"
MAX_ATTEMPTS_PER_EPISODE = 3  # give up when the expert fails this often (it succeeds > 95 % of the time)
WORKER_TIMEOUT_SECONDS = 600  # one episode takes seconds; a worker this late is stuck, so fail, never hang

_worker_env = None  # one env (and renderer) per worker process, see `_start_worker`


def generate(
    task: str,
    episodes: int,
    out: str,
    workers: int = 1,
    image_size: int = 224,
    seed: int = 0,
    overwrite: bool = False,
) -> str:
    """Write ``episodes`` successful expert demonstrations of ``task`` as a shard set.

    Args:
        task: a task of `cage.sim.TASKS` (``transport``, ``dumping``).
        episodes: number of demonstrations to keep.
        out: output folder of the shard set.
        workers: processes running episodes in parallel (each with its own renderer); 1 runs in-process.
        image_size: side of the square RGB and depth images.
        seed: first candidate seed; episode seeds are recorded in each episode's metadata.
        overwrite: replace an existing shard set in ``out``.

    Returns:
        Path of the written manifest.

    With ``workers > 1`` the workers come from a fork server (or are spawned), so a script that calls this
    needs the usual ``if __name__ == "__main__":`` guard.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    if episodes < 1 or workers < 1:
        raise ValueError(f"episodes and workers must be >= 1, got {episodes=}, {workers=}")
    from cage.data.shards import write_shards  # here, not at the top: workers import this module, torch-free

    stream = demonstrations(task, episodes, workers, image_size, seed)
    source = generated_source(task, image_size, seed)
    manifest = write_shards(
        stream, Path(out), fps=CONTROL_HZ, progress=False, overwrite=overwrite, source=source
    )
    return str(manifest)


def generated_source(task: str, image_size: int, seed: int = 0) -> dict[str, object]:
    """The ``source`` a generated shard set's manifest records: the task, its expert and the expert's
    revision, the image size and the first candidate seed."""
    expert = EXPERTS[task]
    return {
        "generator": SIM_GENERATOR,
        "task": task,
        "expert": expert.__name__,
        "expert_revision": expert.revision,
        "image_size": image_size,
        "first_seed": seed,
    }


def outdated(source: Any, task: str | None = None) -> str | None:
    """Why demonstrations whose manifest records ``source`` are not what this cage's expert of ``task``
    (None: the task ``source`` names) makes; None when they are. A policy trained on them would learn
    motions the expert no longer makes."""
    if task is None:
        task = source.get("task") if isinstance(source, dict) else None
        if task not in TASKS:
            return f"field 'source.task' is {task!r}, none of this cage's tasks ({', '.join(TASKS)})"
    expected = generated_source(task, image_size=0)
    expert = f"{expected['expert']} revision {expected['expert_revision']}"
    current = f"this cage's {task} demonstrations come from {expert}"
    if not isinstance(source, dict):
        written = "the set was written before cage recorded which expert made it"
        return f"no field 'source' ({written}), but {current}"
    for field in ("generator", "task", "expert", "expert_revision"):
        if source.get(field) != expected[field]:
            return f"field 'source.{field}' is {source.get(field)!r}, but {current}"
    return None


def demonstrations(
    task: str, episodes: int, workers: int = 1, image_size: int = 224, seed: int = 0
) -> Iterator[Episode]:
    """The first ``episodes`` successful expert episodes over seeds ``seed, seed + 1, ...``, in seed order.

    Args:
        task: a task of `cage.sim.TASKS`.
        episodes: number of successful episodes to yield.
        workers: processes running episodes in parallel; 1 runs in-process.
        image_size: side of the square RGB and depth images.
        seed: first candidate seed.

    Yields:
        Validated episodes, with their seed, stages and task info in the metadata.

    Raises:
        RuntimeError: when more than MAX_ATTEMPTS_PER_EPISODE x ``episodes`` attempts were needed.
    """
    max_attempts = MAX_ATTEMPTS_PER_EPISODE * episodes
    kept = attempts = 0
    bar = progress_bar(total=episodes, desc=f"generating {task} demos", unit="episode")
    try:
        for candidate, episode in _attempts(task, image_size, itertools.count(seed), workers, episodes):
            attempts += 1
            if episode is not None:
                kept += 1
                bar.update(1)
                yield episode
                if kept == episodes:
                    return
            bar.set_postfix(failed=attempts - kept)
            if attempts >= max_attempts:
                raise RuntimeError(
                    f"{task}: only {kept} of {attempts} expert episodes succeeded (seeds {seed}..{candidate})"
                )
    finally:
        bar.close()


def _attempts(task: str, image_size: int, seeds: Iterator[int], workers: int, wanted: int):
    """(seed, Episode or None on failure) in seed order, until the consumer stops asking.

    With workers, no more episodes are in flight than could still be needed (``wanted`` minus those
    kept), and never more than two per worker, so results never pile up in memory.
    """
    if workers == 1:
        _start_worker(task, image_size)
        try:
            for candidate in seeds:
                yield candidate, _episode(candidate)
        finally:
            _close_worker()
        return
    # Never fork this process: it may hold GL state or threads (torch, a renderer of its own), and forked
    # workers then deadlock. A fork server is a fresh process that imports the main module once (for the
    # `cage` command that means torch, ~10 s) and forks clean workers from it; spawn where there is none.
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    context = multiprocessing.get_context(method)
    pool = context.Pool(workers, initializer=_start_worker, initargs=(task, image_size))
    pending: collections.deque = collections.deque()
    graceful = False
    try:
        kept = 0
        while True:
            while len(pending) < min(2 * workers, wanted - kept):
                candidate = next(seeds)
                pending.append((candidate, pool.apply_async(_episode, (candidate,))))
            candidate, result = pending.popleft()
            try:
                episode = result.get(timeout=WORKER_TIMEOUT_SECONDS)
            except multiprocessing.TimeoutError as exc:
                raise RuntimeError(
                    f"{task}: no worker returned the episode of seed {candidate} "
                    f"within {WORKER_TIMEOUT_SECONDS} s"
                ) from exc
            kept += episode is not None
            yield candidate, episode
    except GeneratorExit:  # the consumer has all it wants
        graceful = not pending
        raise
    finally:
        if graceful:  # let the workers exit, closing their renderers
            pool.close()
        else:  # an error, or episodes still in flight
            pool.terminate()
        pool.join()


def _start_worker(task: str, image_size: int) -> None:
    global _worker_env
    _worker_env = TabletopEnv(task, level=TRAINING_LEVEL, image_size=image_size)
    # Pool workers leave through os._exit: this runs the renderer's close() on their way out.
    multiprocessing.util.Finalize(_worker_env, _worker_env.close, exitpriority=10)


def _close_worker() -> None:
    global _worker_env
    if _worker_env is not None:
        _worker_env.close()
        _worker_env = None


def _episode(seed: int) -> Episode | None:
    """The expert episode of ``seed`` in this process's env, or None if the expert failed."""
    env = _worker_env
    rollout = seeded_rollout(env, seed)
    if not rollout.success:
        return None
    observations = rollout.observations
    camera = env.camera_params()["fixed"]
    return Episode(
        frames={cam: np.stack([o["images"][cam] for o in observations]) for cam in CAMERAS},
        depth={"fixed": np.stack([o["depth"]["fixed"] for o in observations])},
        proprio=np.stack([o["proprio"] for o in observations]).astype(np.float32),
        action=rollout.actions.astype(np.float32),
        timestamps=np.arange(len(observations), dtype=np.float64) / env.control_hz,
        intrinsics={"fixed": camera["intrinsics"]},
        extrinsics={"fixed": camera["extrinsics"]},
        metadata={
            "task": env.spec.name,
            "source": "sim",
            "level": env.level.name,
            "seed": int(seed),
            "success": True,
            "stages": rollout.stages,
            "task_info": rollout.info,
            "init": rollout.init,
            "expert": EXPERTS[env.spec.name].__name__,
        },
    ).validate()
