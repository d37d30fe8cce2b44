"""`cage curve`: closed-loop success of the checkpoints a run kept, against training steps."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cage import tracking
from cage.cli import main
from cage.evaluation.curve import kept_checkpoints, learning_curve
from cage.policies.checkpoint import export_checkpoint
from tests.conftest import TINY, TRANSPORT

KEEP_EVERY_EPOCH = """
trainer:
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {filename: "step{step:06d}", auto_insert_metric_name: false, every_n_epochs: 1,
                  save_top_k: -1, save_on_train_epoch_end: true, save_last: true}
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, synthetic_shards: Path) -> Path:
    """A `cage fit` run folder with a checkpoint kept after each of two one-batch epochs, and last."""
    root = tmp_path_factory.mktemp("runs")
    config = root / "keep.yaml"
    config.write_text(KEEP_EVERY_EPOCH)
    args = ["fit", "--config", TRANSPORT, "--config", TINY, "--config", str(config), "--data.shards",
            str(synthetic_shards), "--trainer.max_epochs", "2", "--trainer.limit_train_batches", "1",
            "--trainer.limit_val_batches", "0", "--trainer.default_root_dir", str(root)]  # fmt: skip
    assert main(args) == 0
    (folder,) = [p.parent for p in root.glob("*/*/checkpoints")]
    return folder


def test_the_curve_evaluates_every_kept_checkpoint_in_step_order(run: Path, tmp_path: Path) -> None:
    assert [p.name for p in kept_checkpoints(run)] == ["step000001.ckpt", "step000002.ckpt"]  # not last.ckpt
    curve = learning_curve(run, "transport", trials=2, out=tmp_path / "curve", max_steps=3, track=False)
    assert [p["global_step"] for p in curve["points"]] == [1, 2]
    assert curve["stages"] == ["reach", "grasp", "drop"] and curve["level"] == "L0"
    for point in curve["points"]:
        assert set(point["success_rate"]) == set(curve["stages"])
        report = tmp_path / "curve" / f"step-{point['global_step']}" / "results.json"
        results = json.loads(report.read_text())
        assert results["settings"]["trials"] == 2 and list(results["levels"]) == ["L0"]
        assert (run / f"policy-step{point['global_step']}" / "model.safetensors").is_file()
    assert json.loads((tmp_path / "curve" / "curve.json").read_text()) == curve
    assert (tmp_path / "curve" / "curve.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_prints_the_curve(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    argv = ["curve", "--run", str(run), "--task", "transport", "--trials", "1", "--max_steps", "2",
            "--out", str(tmp_path / "c"), "--threads", "1"]  # fmt: skip
    assert main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split() == ["step", "epoch", "reach", "grasp", "drop"] and len(lines) == 3


def test_a_run_without_kept_checkpoints_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        kept_checkpoints(tmp_path)
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "last.ckpt").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="no checkpoints kept along the run"):
        kept_checkpoints(tmp_path)


def test_a_final_policy_newer_than_the_kept_checkpoints_ends_the_curve(run: Path, tmp_path: Path) -> None:
    final = export_checkpoint(run / "checkpoints" / "last.ckpt", out=run / "policy", overwrite=True)
    try:  # as if max_time had cut the run after its last kept epoch
        (final / "training.json").write_text(tracking.training_state_text(7, 3, "average", None))
        curve = learning_curve(run, "transport", trials=1, out=tmp_path / "c", max_steps=2)
        assert [p["global_step"] for p in curve["points"]] == [1, 2, 7]
        assert curve["points"][-1]["checkpoint"] == str(final)
        # Logged on the run at the kept checkpoints' steps only: step 7's metrics and report are the
        # final evaluation's, and a 6-trial curve point must not replace them.
        reference = tracking.read_run_reference(run / "policy-step1")
        history = reference.client().get_metric_history(reference.run_id, "eval/transport/L0/reach")
        assert {m.step for m in history} == {1, 2}  # (the CLI test's curve logged there too)
    finally:
        shutil.rmtree(final)  # the run fixture is shared


def test_a_curve_is_replaced_whole_or_refused_before_any_rollout(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    learning_curve(run, "transport", trials=1, out=out, max_steps=2, track=False)
    (out / "curve.json").unlink()  # as if cut off before its end: the points' reports remain
    with pytest.raises(FileExistsError, match=r"step-1 already holds a curve's point"):
        learning_curve(run, "transport", trials=1, out=out, max_steps=2, track=False)
    curve = learning_curve(run, "transport", trials=1, out=out, max_steps=2, track=False, overwrite=True)
    assert [p["global_step"] for p in curve["points"]] == [1, 2]
