"""`cage.policies.checkpoint`: bad checkpoints are one clear error, and nothing is unpickled."""

from __future__ import annotations

import collections
from pathlib import Path

import pytest
import torch

from cage.policies.checkpoint import export_checkpoint, load_checkpoint
from tests.test_policy_cage import tiny_cage


def lightning_like_checkpoint(policy, **overrides) -> dict:
    hparams = {"_class_path": "cage.policies.CAGE", **dict(policy.hparams)}
    return {"state_dict": policy.state_dict(), "hyper_parameters": hparams, "global_step": 7, "epoch": 1,
            **overrides}  # fmt: skip


def test_a_checkpoint_without_ema_or_manifest_exports_its_weights(tmp_path: Path) -> None:
    policy = tiny_cage()
    torch.save(lightning_like_checkpoint(policy), tmp_path / "epoch=1.ckpt")
    folder = export_checkpoint(tmp_path / "epoch=1.ckpt")
    assert folder == tmp_path / "policy-step7"
    assert '"weights": "current"' in (folder / "training.json").read_text()  # no EMA in this checkpoint
    assert not (folder / "manifest.json").exists() and not (folder / "tracking.json").exists()
    loaded, info = load_checkpoint(tmp_path / "epoch=1.ckpt")
    assert not info["averaged"] and info["global_step"] == 7
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_an_export_replaces_only_a_policy_folder_and_only_when_asked(tmp_path: Path) -> None:
    ckpt = tmp_path / "epoch=1.ckpt"
    torch.save(lightning_like_checkpoint(tiny_cage()), ckpt)
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="runs: exists; pass --overwrite true"):
        export_checkpoint(ckpt, out=runs)
    with pytest.raises(FileExistsError, match=r"runs: exists and is not a policy folder \(no config.json\)"):
        export_checkpoint(ckpt, out=runs, overwrite=True)
    assert [p.name for p in runs.iterdir()] == ["notes.txt"]
    folder = export_checkpoint(ckpt, out=tmp_path / "policy")
    (folder / "stale.txt").write_text("from an earlier export")
    assert export_checkpoint(ckpt, out=folder, overwrite=True) == folder
    assert not (folder / "stale.txt").exists()
    # The checkpoint's own default folder is its export: exporting again replaces it without asking.
    assert export_checkpoint(ckpt) == export_checkpoint(ckpt) == tmp_path / "policy-step7"


def test_a_checkpoint_with_one_reach_for_every_axis_loads_as_the_same_normalization(tmp_path: Path) -> None:
    policy = tiny_cage()
    policy.action_codec.set_bounds([0.1, -0.3, 0.0], [0.7, 0.3, 0.4], 0.09, reach=0.25)
    checkpoint = lightning_like_checkpoint(policy)
    checkpoint["state_dict"]["action_codec.reach"] = torch.tensor(
        0.25
    )  # as written before the per-axis reach
    torch.save(checkpoint, tmp_path / "old.ckpt")
    loaded, _ = load_checkpoint(tmp_path / "old.ckpt")
    assert loaded.action_codec.bounds() == policy.action_codec.bounds()


class Payload:
    """Not a tensor or a plain container: unpickling it would run arbitrary code."""


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("text", "cannot read as a weights-only"),
        ({"state_dict": {}}, r"'hyper_parameters._class_path' is missing"),
        ({"hyper_parameters": {"_class_path": "cage.policies.CAGE"}}, "'state_dict' is missing"),
        ({"state_dict": {}, "hyper_parameters": {"_class_path": "os.system"}}, "is not a DiffusionPolicy"),
        ({"state_dict": {}, "hyper_parameters": {"_class_path": "cage.policies.CAGE", "depth": 3}},
         "'hyper_parameters' does not fit CAGE"),
        ({"state_dict": {}, "hyper_parameters": {"_class_path": "cage.policies.CAGE"}, "x": Payload()},
         "cannot read as a weights-only"),
    ],
)  # fmt: skip
def test_bad_checkpoints_are_one_clear_error_naming_the_file(content, message: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.ckpt"
    if content == "text":
        path.write_text("not a checkpoint")
    else:
        torch.save(content, path)
    with pytest.raises(ValueError, match=message) as error:
        export_checkpoint(path)
    assert str(path) in str(error.value)
    assert [p.name for p in tmp_path.iterdir()] == ["bad.ckpt"], "nothing written"


def test_mismatched_weights_are_one_clear_error(tmp_path: Path) -> None:
    checkpoint = lightning_like_checkpoint(tiny_cage())
    checkpoint["state_dict"] = collections.OrderedDict(list(checkpoint["state_dict"].items())[1:])
    torch.save(checkpoint, tmp_path / "partial.ckpt")
    with pytest.raises(ValueError, match=r"partial\.ckpt: field 'state_dict' does not match .*missing"):
        load_checkpoint(tmp_path / "partial.ckpt")
