"""Scripted experts, one per task, acting through `TabletopEnv.step` like a policy."""

from __future__ import annotations

import numpy as np

from cage.sim.env import TabletopEnv
from cage.sim.experts.base import Rollout, ScriptedExpert, Waypoint, run_expert
from cage.sim.experts.dumping import DumpingExpert
from cage.sim.experts.transport import TransportExpert
from cage.sim.tasks import sample_init

EXPERTS: dict[str, type[ScriptedExpert]] = {"transport": TransportExpert, "dumping": DumpingExpert}


def make_expert(env: TabletopEnv, rng: np.random.Generator) -> ScriptedExpert:
    """The scripted expert of ``env``'s task."""
    return EXPERTS[env.spec.name](env, rng)


def seeded_rollout(env: TabletopEnv, seed: int) -> Rollout:
    """The expert's rollout in ``env`` from the initial state and the variations drawn from ``seed``.

    The same seed gives the same episode (for a given level and image size): ``numpy.random.default_rng
    (seed)`` draws the initial state first (`cage.sim.sample_init`), then the expert's variations.
    """
    rng = np.random.default_rng(seed)
    init = sample_init(env.spec, rng)
    return run_expert(env, make_expert(env, rng), init)


def expert_path(env: TabletopEnv, init: dict, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """What the expert does from ``init`` (its variations drawn from ``seed``): float32 (T, 10) measured TCP
    poses and widths before each of its commands, and the (T - 1, 10) commands between them."""
    rollout = run_expert(env, make_expert(env, np.random.default_rng(seed)), init)
    poses = np.stack([observation["proprio"] for observation in rollout.observations]).astype(np.float32)
    return poses, rollout.actions[:-1].astype(np.float32)


__all__ = [
    "EXPERTS",
    "Rollout",
    "ScriptedExpert",
    "Waypoint",
    "expert_path",
    "make_expert",
    "run_expert",
    "seeded_rollout",
]
