"""What an episode leaves behind: its record (one entry of ``results.json``) and video frames."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from cage import constants as K


@dataclass(frozen=True)
class VideoFrame:
    """The images of one control step, for the rollout video.

    Attributes:
        step: control step of the observation.
        images: camera -> uint8 (H, W, 3).
    """

    step: int
    images: dict[str, np.ndarray]

    @classmethod
    def of(cls, step: int, obs: Mapping[str, Any]) -> VideoFrame:
        return cls(step, {c: np.array(image, dtype=np.uint8) for c, image in obs[K.IMAGES].items()})


@dataclass(frozen=True)
class Trajectory:
    """What the robot did in one episode, step by step (``trajectories.npz`` of a report).

    Attributes:
        poses: float32 (steps + 1, 10): the observation's TCP pose and width (xyz, rot6d, width) before
            every command and after the last one.
        commands: float32 (steps, 10): the commands sent with ``env.step``, post-processed.
    """

    poses: np.ndarray
    commands: np.ndarray


@dataclass
class TrialRecord:
    """What one episode did; `to_json` of it is one entry of ``results.json``.

    Attributes:
        trial: index of the trial (and of its evaluation position).
        seed: the torch seed set before the batch of trials this one ran in (its sampling noise).
        position: the ``init`` passed to ``env.reset``.
        stages: stage -> reached, in the task's order.
        first_reached: stage -> first control step after which it was reached (None: never).
        task_info: the environment's task extras at the end (e.g. balls in the bowl).
        steps: control steps executed.
        success: every stage reached.
        predictions: chunks predicted for this trial.
        inference_s: this trial's share of the seconds in ``predict_action`` (a batched call is
            split evenly over the trials in it).
        env_s: seconds spent in ``env.reset`` and ``env.step`` (physics and rendering).
        trajectory: the poses and commands of the episode (not part of ``results.json``).
    """

    trial: int
    seed: int
    position: dict[str, Any] | None
    stages: dict[str, bool] = field(default_factory=dict)
    first_reached: dict[str, int | None] = field(default_factory=dict)
    task_info: dict[str, Any] = field(default_factory=dict)
    steps: int = 0
    success: bool = False
    predictions: int = 0
    inference_s: float = 0.0
    env_s: float = 0.0
    trajectory: Trajectory | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict[str, Any]:
        """The ``results.json`` entry: every field but the trajectory."""
        return jsonable({f.name: getattr(self, f.name) for f in fields(self) if f.name != "trajectory"})


def jsonable(value: Any) -> Any:
    """Mappings, sequences, numpy arrays and scalars -> plain JSON types; anything else -> its str."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)
