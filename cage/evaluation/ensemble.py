"""Temporal ensemble of overlapping action chunks (Zhao et al., ACT), as CAGE deploys it.

A policy predicts a chunk of T_a future poses every few control steps, so several chunks cover the same
step. The command for step t is their weighted average, with weight ``exp(-k * i)`` for the i-th
covering chunk (i = 0 the oldest) and one coefficient k per dimension group: translation (xyz),
rotation (rot6d) and gripper width. A positive k trusts older predictions (smooth motion); a negative
k trusts newer ones (the official evaluation uses -0.1 for the width so that the gripper reacts
quickly). The averaged rot6d is re-orthonormalized, since a mean of rotations is not a rotation.

Nothing here knows about the simulator: the same object runs the real-robot control loop.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np
import torch

from cage.constants import ACTION_DIM, ENSEMBLE_HORIZON, ENSEMBLE_K
from cage.data.actions import matrix_to_rot6d, rot6d_to_matrix

# Slices of the 10-D pose that share one smoothing coefficient: translation, rotation, width.
GROUPS = (slice(0, 3), slice(3, 9), slice(9, 10))


def check_schedule(inference_interval: int, ensemble_horizon: int) -> None:
    """A prediction every ``inference_interval`` steps must reach the next one: 1 <= interval <= horizon,
    otherwise some steps are covered by no chunk at all."""
    if not 1 <= inference_interval <= ensemble_horizon:
        raise ValueError(
            f"need 1 <= inference_interval <= ensemble_horizon, got {inference_interval=}, "
            f"{ensemble_horizon=}"
        )


class TemporalEnsemble:
    """Averages all stored chunk predictions that cover a control step.

    Chunks are weighted per prediction, as ACT defines the ensemble. The official CAGE agent
    (``agent/cage.py``) writes each chunk into the rows of its step buffer up to the next prediction,
    so there an older chunk counts once per control step it was the newest (4 times with a
    prediction every 4 steps); with k = 0.05 the two weightings differ by a few percent.

    Args:
        horizon: how many leading steps of each chunk are kept (official: the first 12 of 20).
        k: smoothing coefficients (translation, rotation, width), or one float for all three; ``None``
            for a group means no averaging there: the newest prediction is taken as it is.
        max_steps: length of the episode in control steps, if bounded; a chunk added at or beyond it
            is a bug in the control loop and raises.
    """

    def __init__(
        self,
        horizon: int = ENSEMBLE_HORIZON,
        k: float | Sequence[float | None] = ENSEMBLE_K,
        max_steps: int | None = None,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon=}")
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {max_steps=}")
        coefficients = (k, k, k) if isinstance(k, (int, float)) else tuple(k)
        if len(coefficients) != len(GROUPS):
            raise ValueError(f"k must be one float or 3 values (translation, rotation, width), got {k=}")
        if any(c is not None and not math.isfinite(c) for c in coefficients):
            raise ValueError(f"k must be finite, got {k=}")
        self.horizon = horizon
        self.k: tuple[float | None, ...] = tuple(None if c is None else float(c) for c in coefficients)
        self.max_steps = max_steps
        # (first step, (h, 10) poses), oldest first; chunks that can no longer cover a step are dropped.
        self._chunks: deque[tuple[int, np.ndarray]] = deque()

    def reset(self) -> None:
        """Forget every chunk (start of an episode)."""
        self._chunks.clear()

    def add(self, step: int, chunk: np.ndarray | torch.Tensor) -> None:
        """Store a chunk whose first row is the command for control step ``step``.

        Args:
            step: control step of the chunk's first row (the step whose observation it was predicted
                from; an asynchronous runtime that finishes later passes that same step, and the rows
                for steps already executed are simply never read).
            chunk: (T_a, 10) absolute target poses; rows past ``horizon`` are ignored.
        """
        chunk = _as_numpy(chunk)
        if chunk.ndim != 2 or chunk.shape[1] != ACTION_DIM or chunk.shape[0] == 0:
            raise ValueError(f"chunk must have shape (T_a, {ACTION_DIM}), got {tuple(chunk.shape)}")
        if not np.isfinite(chunk).all():
            raise ValueError(f"chunk for step {step} has non-finite values")
        if self.max_steps is not None and not 0 <= step < self.max_steps:
            raise ValueError(f"step {step} outside the episode [0, {self.max_steps})")
        if self._chunks and step < self._chunks[-1][0]:
            raise ValueError(f"chunks must arrive in step order: {step} after {self._chunks[-1][0]}")
        # Steps only move forward, so a chunk that ends before this step is never read again.
        while self._chunks and self._chunks[0][0] + len(self._chunks[0][1]) <= step:
            self._chunks.popleft()
        self._chunks.append((step, chunk[: self.horizon].astype(np.float64)))

    def action(self, step: int) -> np.ndarray:
        """The ensembled command for control step ``step``.

        Returns:
            (10,) float32 pose: xyz, rot6d of a proper rotation, width.

        Raises:
            LookupError: no stored chunk covers ``step`` (predictions must come at least every
                ``horizon`` steps).
        """
        covering = [chunk[step - s] for s, chunk in self._chunks if s <= step < s + len(chunk)]
        if not covering:
            raise LookupError(
                f"no predicted chunk covers step {step}; predict at least every {self.horizon} steps"
            )
        predictions = np.stack(covering)  # (n, 10), oldest first
        weights = ensemble_weights(len(covering), self.k)  # (n, 10)
        pose = (weights * predictions).sum(axis=0)
        rotation = rot6d_to_matrix(torch.from_numpy(pose[3:9]))
        pose[3:9] = matrix_to_rot6d(rotation).numpy()
        return pose.astype(np.float32)


def ensemble_weights(n: int, k: Sequence[float | None]) -> np.ndarray:
    """Normalized weights of ``n`` predictions (oldest first) for each of the 10 dimensions.

    Args:
        n: number of predictions covering the step.
        k: coefficient per group (translation, rotation, width); ``None``: all weight on the newest.

    Returns:
        (n, 10) weights; each column sums to 1.
    """
    index = np.arange(n, dtype=np.float64)
    weights = np.empty((n, ACTION_DIM))
    for group, coefficient in zip(GROUPS, k, strict=True):
        if coefficient is None:
            column = (index == n - 1).astype(np.float64)
        else:
            # Shifted by the largest exponent so that a large |k| * n cannot overflow.
            exponent = -coefficient * index
            column = np.exp(exponent - exponent.max())
        weights[:, group] = (column / column.sum())[:, None]
    return weights


def _as_numpy(chunk: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(chunk, torch.Tensor):
        return chunk.detach().to("cpu", torch.float64).numpy()
    return np.asarray(chunk, dtype=np.float64)
