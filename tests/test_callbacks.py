"""EMA with Diffusion Policy's warm-up; ClosedLoopSuccess's settings (its fit: tests/test_tracking.py)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.optim.swa_utils import AveragedModel

from cage.callbacks import ClosedLoopSuccess, DiffusionEMA
from tests.test_policy_cage import tiny_cage


def dp_decay(optimization_step: int, power: float = 0.75, inv_gamma: float = 1.0, max_value: float = 0.9999):
    """Diffusion Policy's EMAModel.get_decay, written out from its formula."""
    step = max(0, optimization_step - 1)
    if step <= 0:
        return 0.0
    return min(max_value, 1 - (1 + step / inv_gamma) ** -power)


@pytest.mark.parametrize("n", [1, 2, 3, 10, 1000, 10**7])
def test_decay_matches_diffusion_policy(n: int) -> None:
    assert float(DiffusionEMA().decay(n)) == pytest.approx(dp_decay(n), abs=1e-9)


def test_average_follows_diffusion_policy_over_updates() -> None:
    """Through AveragedModel as the callback uses it: every float tensor (parameters and buffers) moves
    by DP's decay at each update; integer buffers (BatchNorm's counter) are copied."""
    model = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.BatchNorm1d(3))
    averaged = AveragedModel(model, use_buffers=True, multi_avg_fn=DiffusionEMA()._ema)
    expected = [t.detach().clone() for t in (*model.parameters(), *model.buffers())]
    for update in range(5):
        with torch.no_grad():
            for tensor in model.parameters():
                tensor.add_(1.0)
        model.train()(torch.randn(4, 2))  # moves the running stats and the integer counter
        averaged.update_parameters(model)
        decay = dp_decay(update)  # AveragedModel counts the copy at the first update as update 0
        current = [t.detach() for t in (*model.parameters(), *model.buffers())]
        expected = [
            c.clone() if update == 0 or not c.is_floating_point() else decay * e + (1 - decay) * c
            for e, c in zip(expected, current, strict=True)
        ]
    got = [t.detach() for t in (*averaged.module.parameters(), *averaged.module.buffers())]
    assert model[1].num_batches_tracked.item() == 5
    for g, e in zip(got, expected, strict=True):
        assert g.dtype == e.dtype
        assert torch.allclose(g, e, atol=1e-6), (g, e)


def test_the_average_shares_frozen_weights_and_averages_what_trains() -> None:
    """A CAGE with a frozen DINOv2 base: the average holds the base's very tensors (no copy), averages
    LoRA and the rest by DP's decay, and after a swap for validation the module's frozen base is intact."""
    policy = tiny_cage()
    ema = DiffusionEMA()
    ema.setup(None, policy, "fit")
    frozen = {n for n, p in policy.named_parameters() if not p.requires_grad}
    assert frozen and len(frozen) < len(list(policy.parameters()))
    average = dict(ema.averaged_module.named_parameters())
    assert set(average) == {n for n, _ in policy.named_parameters()}
    for name, parameter in policy.named_parameters():
        shared = average[name].data_ptr() == parameter.data_ptr()
        assert shared == (name in frozen), name
    base_before = {n: p.detach().clone() for n, p in policy.named_parameters() if n in frozen}
    trained_start = {n: p.detach().clone() for n, p in policy.named_parameters() if n not in frozen}
    expected = {}
    for update in range(3):
        with torch.no_grad():
            for parameter in policy.parameters():
                if parameter.requires_grad:
                    parameter.add_(1.0)
        ema._average_model.update_parameters(policy)
        decay = dp_decay(update)  # update 0 copies (decay 0)
        expected = {
            n: decay * expected.get(n, 0.0) + (1 - decay) * (v + update + 1) for n, v in trained_start.items()
        }
    for name, value in expected.items():
        assert torch.allclose(average[name].detach(), value, atol=1e-6), name
    ema._swap_models(policy)
    ema._swap_models(policy)
    for name, value in base_before.items():
        assert torch.equal(dict(policy.named_parameters())[name].detach(), value), name


def test_a_checkpoint_written_after_training_ends_holds_the_trained_weights_as_current() -> None:
    """At the end of training the average replaces the module's weights, and ModelCheckpoint (run after
    the EMA) may still write last.ckpt: its current_model_state, what a resumed fit goes on from, is the
    weights that trained, its state_dict the average."""
    policy = tiny_cage()
    ema = DiffusionEMA()
    ema.setup(None, policy, "fit")
    ema.on_fit_start(SimpleNamespace(), policy)
    for _ in range(3):
        with torch.no_grad():
            for parameter in policy.parameters():
                if parameter.requires_grad:
                    parameter.add_(torch.randn_like(parameter))
        ema._average_model.update_parameters(policy)
    trained = {k: v.clone() for k, v in policy.state_dict().items()}
    average = {k: v.clone() for k, v in ema.averaged_module.state_dict().items()}
    ema.on_train_end(None, policy)
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in average.items())  # exported: the average
    checkpoint = {"state_dict": policy.state_dict()}
    ema.on_save_checkpoint(None, policy, checkpoint)
    moved = [k for k in trained if not torch.equal(trained[k], average[k])]
    assert moved, "the average differs from the trained weights"
    for key, value in trained.items():
        assert torch.equal(checkpoint["current_model_state"][key], value), key
        assert torch.equal(checkpoint["state_dict"][key], average[key]), key


def test_bad_decay_bounds() -> None:
    with pytest.raises(ValueError, match="max_decay"):
        DiffusionEMA(max_decay=1.0)


def test_a_success_checkpoint_on_another_cadence_than_the_evaluations_is_refused() -> None:
    callback = ClosedLoopSuccess("transport", every_n_epochs=5)
    aligned = ModelCheckpoint(monitor="eval/transport/L0/score", mode="max", every_n_epochs=5)
    by_loss = ModelCheckpoint(monitor="val/loss", every_n_epochs=1)
    callback.setup(SimpleNamespace(checkpoint_callbacks=[aligned, by_loss]), None, "fit")
    off = ModelCheckpoint(monitor="eval/transport/L0/drop", mode="max", every_n_epochs=1)
    with pytest.raises(ValueError, match="checks every 1 epochs, ClosedLoopSuccess evaluates every 5"):
        callback.setup(SimpleNamespace(checkpoint_callbacks=[off]), None, "fit")
    with pytest.raises(ValueError, match="every_n_epochs >= 1 and trials >= 1"):
        ClosedLoopSuccess("transport", trials=0)
    with pytest.raises(ValueError, match="precision must be one of"):
        ClosedLoopSuccess("transport", precision="fp16")
