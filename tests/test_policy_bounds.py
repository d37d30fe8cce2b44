"""Normalization bounds: a fit takes the data's; a checkpoint's win in every later stage."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import pytest

from cage.data.datamodule import DemoDataModule
from tests.test_policy_cage import tiny_cage

TRAINED = ([0.2, -0.4, -0.1], [0.8, 0.4, 0.5])  # the bounds the checkpoint was trained with
OTHER = ([0.0, -0.6, -0.2], [1.0, 0.6, 0.6])  # the bounds another shard set would give


class SeenBounds(pl.Callback):
    """The data module's and the policy's lower workspace corner at every batch of every stage."""

    def __init__(self) -> None:
        self.seen: list[tuple[list[float], list[float]]] = []

    def _record(self, trainer: pl.Trainer, module: pl.LightningModule, *_) -> None:
        data = trainer.datamodule.action_codec.bounds()["workspace_low"]
        self.seen.append((data, module.action_codec.bounds()["workspace_low"]))

    on_train_batch_start = on_validation_batch_start = on_test_batch_start = on_predict_batch_start = _record


def trainer(**kwargs) -> pl.Trainer:
    settings = dict(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, limit_train_batches=1, limit_val_batches=1, limit_test_batches=1,
        limit_predict_batches=1,
    )  # fmt: skip
    return pl.Trainer(**{**settings, **kwargs})


def data(shards: Path, bounds: tuple[list[float], list[float]]) -> DemoDataModule:
    low, high = bounds
    return DemoDataModule(str(shards), batch_size=2, num_workers=0, workspace_low=low, workspace_high=high)


@pytest.fixture(scope="module")
def checkpoint(synthetic_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    fit = trainer(max_steps=1, limit_val_batches=0)
    fit.fit(tiny_cage(), datamodule=data(synthetic_shards, TRAINED))
    path = tmp_path_factory.mktemp("ckpt") / "trained.ckpt"
    fit.save_checkpoint(path)
    return path


@pytest.mark.parametrize("stage", ["validate", "test", "predict", "fit"])
def test_the_checkpoints_bounds_win_over_the_data_modules(
    stage: str, checkpoint: Path, synthetic_shards: Path
) -> None:
    seen = SeenBounds()
    run = trainer(max_steps=2, callbacks=[seen])  # fit: resumes at step 1 for one more step
    getattr(run, stage)(tiny_cage(), datamodule=data(synthetic_shards, OTHER), ckpt_path=str(checkpoint))
    assert seen.seen, f"{stage} made no batch"
    for data_low, policy_low in seen.seen:
        assert data_low == pytest.approx(TRAINED[0]) and policy_low == pytest.approx(TRAINED[0])


def test_a_fit_takes_the_datas_bounds_and_other_stages_keep_the_policys(synthetic_shards: Path) -> None:
    policy = tiny_cage()
    trainer(max_steps=1, limit_val_batches=0).fit(policy, datamodule=data(synthetic_shards, TRAINED))
    assert policy.action_codec.bounds()["workspace_low"] == pytest.approx(TRAINED[0])
    seen = SeenBounds()
    datamodule = data(synthetic_shards, OTHER)
    trainer(callbacks=[seen]).validate(policy, datamodule=datamodule)  # e.g. a policy from a folder
    assert seen.seen and all(d == pytest.approx(TRAINED[0]) for d, _ in seen.seen)
    assert policy.action_codec.bounds()["workspace_low"] == pytest.approx(TRAINED[0])
