"""EMA with Diffusion Policy's warm-up."""

from __future__ import annotations

import pytest
import torch

from cage.callbacks import DiffusionEMA


def dp_decay(optimization_step: int, power: float = 0.75, inv_gamma: float = 1.0, max_value: float = 0.9999):
    """Diffusion Policy's EMAModel.get_decay, written out from its formula."""
    step = max(0, optimization_step - 1)
    if step <= 0:
        return 0.0
    return min(max_value, 1 - (1 + step / inv_gamma) ** -power)


@pytest.mark.parametrize("n", [1, 2, 3, 10, 1000, 10**7])
def test_decay_matches_diffusion_policy(n: int) -> None:
    assert float(DiffusionEMA().decay(n)) == pytest.approx(dp_decay(n), abs=1e-9)


def test_average_moves_towards_the_weights() -> None:
    ema = DiffusionEMA()
    averaged, current = torch.zeros(3), torch.ones(3)
    out = ema._ema(averaged, current, torch.tensor(3))
    decay = dp_decay(3)
    assert torch.allclose(out, torch.full((3,), 1 - decay))


def test_bad_decay_bounds() -> None:
    with pytest.raises(ValueError, match="max_decay"):
        DiffusionEMA(max_decay=1.0)
