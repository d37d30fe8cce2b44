"""Temporal ensemble: pass-through of one chunk, the weights, a hand-computed two-chunk average."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cage.data.actions import matrix_to_rot6d
from cage.evaluation.ensemble import TemporalEnsemble, ensemble_weights

IDENTITY_6D = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]


def rz(angle: float) -> np.ndarray:
    """rot6d (first two rows) of a rotation by ``angle`` about z."""
    c, s = math.cos(angle), math.sin(angle)
    return matrix_to_rot6d(torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])).numpy()


def chunk(xyz: tuple[float, float, float], rot6d, width: float, length: int = 20) -> np.ndarray:
    row = np.concatenate([xyz, rot6d, [width]])
    return np.tile(row, (length, 1))


def test_a_single_chunk_passes_through_for_its_first_horizon_steps() -> None:
    rng = np.random.default_rng(0)
    poses = np.concatenate(
        [rng.uniform(0.1, 0.5, (20, 3)), np.stack([rz(a) for a in rng.uniform(-3, 3, 20)]),
         rng.uniform(0, 0.1, (20, 1))], axis=1,
    )  # fmt: skip
    ensemble = TemporalEnsemble(horizon=12)
    ensemble.add(3, torch.from_numpy(poses))
    for step in range(3, 15):
        np.testing.assert_allclose(ensemble.action(step), poses[step - 3], atol=1e-6)
    with pytest.raises(LookupError, match="no predicted chunk covers step 15"):
        ensemble.action(15)  # only the first 12 rows are kept


def test_weights_decay_with_positive_k_and_favour_newer_predictions_with_negative_k() -> None:
    weights = ensemble_weights(3, (0.05, 0.05, -0.1))
    np.testing.assert_allclose(weights.sum(axis=0), 1.0)
    expected_xyz = np.exp(-0.05 * np.arange(3)) / np.exp(-0.05 * np.arange(3)).sum()
    np.testing.assert_allclose(weights[:, 0], expected_xyz)
    np.testing.assert_allclose(weights[:, 3:9], np.repeat(expected_xyz[:, None], 6, axis=1))
    expected_width = np.exp(0.1 * np.arange(3)) / np.exp(0.1 * np.arange(3)).sum()
    np.testing.assert_allclose(weights[:, 9], expected_width)
    assert weights[0, 0] > weights[2, 0] and weights[0, 9] < weights[2, 9]
    # None: no averaging in that group, the newest prediction wins.
    np.testing.assert_allclose(ensemble_weights(3, (None, 0.0, 0.0))[:, 0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(ensemble_weights(3, (None, 0.0, 0.0))[:, 9], [1 / 3] * 3)


def test_two_overlapping_chunks_average_as_computed_by_hand() -> None:
    ensemble = TemporalEnsemble(horizon=12, k=(0.05, 0.05, -0.1), max_steps=100)
    ensemble.add(0, chunk((0.0, 0.0, 0.1), IDENTITY_6D, 0.0))
    ensemble.add(4, chunk((1.0, 0.0, 0.1), rz(math.pi / 2), 0.08))
    np.testing.assert_allclose(ensemble.action(3), [0.0, 0.0, 0.1, *IDENTITY_6D, 0.0], atol=1e-7)

    action = ensemble.action(5)  # covered by both: i = 0 the old chunk, i = 1 the new one
    w_new = math.exp(-0.05) / (1 + math.exp(-0.05))
    assert action[0] == pytest.approx(w_new, abs=1e-6)  # 0.4875: leans to the older chunk
    assert action[2] == pytest.approx(0.1, abs=1e-7)
    width_new = math.exp(0.1) / (1 + math.exp(0.1))
    assert action[9] == pytest.approx(0.08 * width_new, abs=1e-6)  # 0.0420: leans to the newer one
    # The mean of rot6d (1-w) * [1, 0, 0 | 0, 1, 0] + w * [0, -1, 0 | 1, 0, 0] is no rotation; after
    # Gram-Schmidt it is the rotation about z by atan2(w, 1 - w).
    np.testing.assert_allclose(action[3:9], rz(math.atan2(w_new, 1 - w_new)), atol=1e-6)

    np.testing.assert_allclose(ensemble.action(12), [1.0, 0.0, 0.1, *rz(math.pi / 2), 0.08], atol=1e-6)


def test_bad_chunks_and_steps_raise() -> None:
    ensemble = TemporalEnsemble(horizon=4, max_steps=10)
    with pytest.raises(ValueError, match="shape"):
        ensemble.add(0, np.zeros((4, 9)))
    with pytest.raises(ValueError, match="non-finite"):
        ensemble.add(0, np.full((4, 10), np.nan))
    with pytest.raises(ValueError, match="outside the episode"):
        ensemble.add(10, chunk((0, 0, 0), IDENTITY_6D, 0.0))
    ensemble.add(4, chunk((0, 0, 0), IDENTITY_6D, 0.0))
    with pytest.raises(ValueError, match="step order"):
        ensemble.add(2, chunk((0, 0, 0), IDENTITY_6D, 0.0))
    with pytest.raises(ValueError, match="k must be"):
        TemporalEnsemble(k=(0.1, 0.1))
