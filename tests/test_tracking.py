"""MLflow tracking of `cage fit` and `cage evaluate`: params, tags, metrics, artifacts, Model Registry."""

from __future__ import annotations

import importlib.metadata
import json
import platform
import socket
from pathlib import Path

import mlflow
import pytest
import torch
import yaml
from mlflow import MlflowClient
from mlflow.exceptions import MlflowException

from cage import tracking
from cage.cli import main
from cage.policies import DiffusionPolicy
from cage.policies.checkpoint import export_checkpoint
from tests.conftest import ROOT, TINY, TRANSPORT


def logger_arg(uri: str, experiment: str) -> str:
    init = {"tracking_uri": uri, "experiment_name": experiment, "log_model": True}
    return json.dumps({"class_path": "lightning.pytorch.loggers.MLFlowLogger", "init_args": init})


def artifact_paths(client: MlflowClient, run_id: str, path: str | None = None) -> set[str]:
    found = set()
    for item in client.list_artifacts(run_id, path):
        found |= artifact_paths(client, run_id, item.path) if item.is_dir else {item.path}
    return found


@pytest.fixture(scope="module")
def tracked_fit(synthetic_shards: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One short tracked fit into its own sqlite store: the run, the store and the exported policy."""
    root = tmp_path_factory.mktemp("tracked")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    code = main(
        ["fit", "--config", TRANSPORT, "--config", TINY, "--data.shards", str(synthetic_shards),
         "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2",
         "--trainer.limit_val_batches", "1", "--trainer.check_val_every_n_epoch", "1",
         "--trainer.default_root_dir", str(root / "runs"),
         "--trainer.logger", logger_arg(uri, "transport/tiny")]
    )  # fmt: skip
    assert code == 0
    (policy,) = list((root / "runs").glob("*/*/policy"))
    reference = tracking.read_run_reference(policy)
    assert reference is not None and reference.tracking_uri == uri
    return {"uri": uri, "run_id": reference.run_id, "policy": policy, "root": root}


def test_fit_records_config_tags_metrics_and_artifacts(tracked_fit: dict, synthetic_shards: Path) -> None:
    client = MlflowClient(tracked_fit["uri"])
    run = client.get_run(tracked_fit["run_id"])
    params, tags, metrics = run.data.params, run.data.tags, run.data.metrics
    assert params["model/class_path"] == "cage.policies.CAGE"
    assert params["model/init_args/token_dim"] == "32"  # the tiny config won over transport.yaml
    assert not {"lr", "token_dim", "_instantiator"} & set(params), "model hparams only once, prefixed"
    assert params["data/batch_size"] == "4"
    assert tags["cage.policy"] == "CAGE" and tags["cage.experiment"] == "transport/tiny"
    assert tags["cage.configs"].split(",")[-1].endswith("tiny_cage.yaml")
    manifest = json.loads((synthetic_shards / "manifest.json").read_text())
    assert tags["cage.data_manifest_sha256"] == tracking.manifest_sha256(manifest)
    assert len(tags["cage.git_commit"]) == 40 and tags["cage.git_dirty"] in ("true", "false")
    assert tags["cage.software.torch"] == importlib.metadata.version("torch")
    assert tags["cage.software.python"] == platform.python_version()
    for name in ("train/loss", "val/loss", "train/lr", "train/samples_per_sec"):
        assert name in metrics, name
    assert metrics["train/samples_per_sec"] > 0
    files = artifact_paths(client, run.info.run_id)
    assert {"config.yaml", "policy/model.safetensors", "policy/tracking.json", "policy/config.json"} <= files
    assert any(f.endswith(".ckpt") for f in files), f"checkpoints are artifacts too: {sorted(files)}"


def test_exported_policy_is_registered_with_last_and_best_aliases(tracked_fit: dict) -> None:
    client = MlflowClient(tracked_fit["uri"])
    name = tracking.registered_model_name("transport/tiny")
    assert name == "transport.tiny"
    for alias in (tracking.LAST_ALIAS, tracking.BEST_ALIAS):
        version = client.get_model_version_by_alias(name, alias)
        assert version.run_id == tracked_fit["run_id"]
        assert version.source == f"runs:/{tracked_fit['run_id']}/policy"
    val_loss = client.get_run(tracked_fit["run_id"]).data.metrics["val/loss"]
    assert version.tags[tracking.MONITOR_TAG] == "val/loss" and version.tags[tracking.MODE_TAG] == "min"
    assert float(version.tags[tracking.SCORE_TAG]) == pytest.approx(val_loss)


def test_a_second_export_into_a_run_leaves_the_registered_weights_alone(tmp_path: Path) -> None:
    """A fit resumed into its own run exports again: a version's source (``runs:/<run>/policy``) is not a
    copy, so the new export goes beside it."""
    from cage.callbacks.run import unused_artifact_path

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    run_id = client.create_run(client.create_experiment("resume")).info.run_id
    (tmp_path / "export").mkdir()
    (tmp_path / "export" / "model.safetensors").write_text("weights")
    assert unused_artifact_path(client, run_id, "policy", 100) == "policy"
    client.log_artifacts(run_id, str(tmp_path / "export"), artifact_path="policy")
    assert unused_artifact_path(client, run_id, "policy", 200) == "policy-step200"
    client.log_artifacts(run_id, str(tmp_path / "export"), artifact_path="policy-step200")
    assert unused_artifact_path(client, run_id, "policy", 200) == "policy-step200-2"


def test_best_alias_follows_the_best_score_of_its_monitor(tmp_path: Path, monkeypatch) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    experiment = client.create_experiment("aliases")
    (tmp_path / "policy").mkdir()
    (tmp_path / "policy" / "config.json").write_text("{}")
    best = []
    registrations = [
        dict(score=float("nan")),  # a diverged run: best only while no version has a finite score
        dict(score=0.5),
        dict(score=float("nan")),
        dict(score=0.7),
        dict(score=0.3),
        dict(score=None),
        # Selected by closed-loop success: takes best from the loss-selected ones, then keeps the highest.
        dict(score=0.2, monitor="eval/transport/L0/score", mode="max"),
        dict(score=0.5, monitor="eval/transport/L0/score", mode="max"),
        dict(score=0.4, monitor="eval/transport/L0/score", mode="max"),
    ]
    for kwargs in registrations:
        run_id = client.create_run(experiment).info.run_id
        client.log_artifacts(run_id, str(tmp_path / "policy"), artifact_path="policy")
        version = tracking.register_policy(tracking.RunReference(uri, run_id), "m", **kwargs)
        best.append(str(client.get_model_version_by_alias("m", tracking.BEST_ALIAS).version))
        assert str(client.get_model_version_by_alias("m", tracking.LAST_ALIAS).version) == version
    assert best == ["1", "2", "2", "2", "5", "5", "7", "8", "8"]
    with pytest.raises(ValueError, match="mode must be 'min' or 'max'"):
        tracking.register_policy(tracking.RunReference(uri, run_id), "m", score=1.0, mode="maximum")

    # Two fits of one experiment ending together: both find no model, one creates it first.
    def not_yet(client, name):  # what the later of the two saw
        monkeypatch.undo()
        raise MlflowException(f"Registered Model with name={name} not found")

    monkeypatch.setattr(MlflowClient, "get_registered_model", not_yet)
    assert tracking.register_policy(tracking.RunReference(uri, run_id), "m", score=1.0) == "10"


def test_closed_loop_success_is_a_training_metric_checkpoints_and_the_registry_select_by(
    synthetic_shards: Path, tmp_path: Path
) -> None:
    """`ClosedLoopSuccess` inside a small fit: its metric reaches ModelCheckpoint's monitor, MLflow's
    history and the registered version's best alias."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monitor = "eval/transport/L0/score"
    # The shipped selection config, with an evaluation every epoch of 1 trial of 3 control steps.
    callbacks = yaml.safe_load((ROOT / "experiments" / "selection" / "closed_loop.yaml").read_text())
    callbacks = callbacks["trainer"]["callbacks"]
    (closed_loop,) = [c for c in callbacks if c["class_path"].endswith("ClosedLoopSuccess")]
    assert callbacks[0]["init_args"]["every_n_epochs"] == closed_loop["init_args"]["every_n_epochs"]
    closed_loop["init_args"].update(every_n_epochs=1, trials=1, max_steps=3, precision="bf16-mixed")
    callbacks[0]["init_args"]["every_n_epochs"] = 1
    code = main(
        ["fit", "--config", TRANSPORT, "--config", TINY, "--data.shards", str(synthetic_shards),
         "--trainer.max_epochs", "2", "--trainer.limit_train_batches", "2",
         "--trainer.limit_val_batches", "1",
         "--trainer.callbacks", json.dumps(callbacks), "--trainer.default_root_dir", str(tmp_path / "runs"),
         "--trainer.logger", logger_arg(uri, "transport/closed-loop")]
    )  # fmt: skip
    assert code == 0
    (run_dir,) = list((tmp_path / "runs").glob("*/*/"))
    steps = sorted(int(p.name.split("-")[1]) for p in (run_dir / "closed_loop").glob("step-*"))
    results = json.loads((run_dir / "closed_loop" / "step-4" / "results.json").read_text())
    assert steps == [2, 4] and results["settings"]["precision"] == "bf16-mixed"
    kept = sorted((run_dir / "checkpoints").glob("success-*.ckpt"))
    assert [p.name for p in kept] == ["success-epoch=0.ckpt", "success-epoch=1.ckpt"]  # the top 3 of 2
    state = torch.load(kept[-1], map_location="cpu", weights_only=True)["callbacks"]
    (checkpointing,) = [v for k, v in state.items() if k.startswith("ModelCheckpoint") and monitor in k]
    assert (
        checkpointing["best_model_score"] is not None
        and 0.0 <= float(checkpointing["best_model_score"]) <= 1.0
    )
    client = MlflowClient(uri)
    reference = tracking.read_run_reference(run_dir / "policy")
    history = client.get_metric_history(reference.run_id, monitor)
    assert [m.step for m in history] == [2, 4]
    for name in ("reach", "grasp", "drop", "seconds"):
        assert client.get_metric_history(reference.run_id, f"eval/transport/L0/{name}"), name
    version = client.get_model_version_by_alias(
        tracking.registered_model_name("transport/closed-loop"), "best"
    )
    assert version.tags[tracking.MONITOR_TAG] == monitor and version.tags[tracking.MODE_TAG] == "max"
    assert float(version.tags[tracking.SCORE_TAG]) == pytest.approx(history[-1].value)


def test_evaluate_records_results_on_the_policy_run(tracked_fit: dict, tmp_path: Path, capsys) -> None:
    """`cage evaluate --ckpt models:/...@best` downloads the policy and logs onto the run that trained it,
    from the store ``--tracking_uri`` names even when the process's global MLflow store is another."""
    previous = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'another.db'}")  # as a logger of another fit leaves it
    try:
        code = main(
            ["evaluate", "--ckpt", "models:/transport.tiny@best", "--tracking_uri", tracked_fit["uri"],
             "--task", "transport", "--trials", "1", "--max_steps", "4", "--level_names", "[L0, L2]",
             "--video", "false", "--out", str(tmp_path / "evaluation")]
        )  # fmt: skip
    finally:
        mlflow.set_tracking_uri(previous)
    assert code == 0
    client = MlflowClient(tracked_fit["uri"])
    run = client.get_run(tracked_fit["run_id"])
    results = json.loads((tmp_path / "evaluation" / "results.json").read_text())
    for level in ("L0", "L2"):
        for stage in ("reach", "grasp", "drop"):
            key = f"eval/transport/{level}/{stage}"
            assert run.data.metrics[key] == results["success_rate"][level][stage]
    files = artifact_paths(client, run.info.run_id, "evaluation")
    assert {"evaluation/transport/results.json", "evaluation/transport/results.csv",
            "evaluation/transport/results.png", "evaluation/transport/positions.json"} <= files  # fmt: skip
    assert tracked_fit["run_id"] in capsys.readouterr().out
    steps = {m.step for m in client.get_metric_history(run.info.run_id, "eval/transport/L0/reach")}
    assert 2 in steps, "the final policy's results are logged at its training step (2 batches)"


def test_a_checkpoint_exports_to_the_policy_that_fit_exported(tracked_fit: dict) -> None:
    """`cage export --ckpt last.ckpt`: the final export's EMA weights, manifest and run, plus its step."""
    (ckpt,) = (tracked_fit["root"] / "runs").glob("*/*/checkpoints/last.ckpt")
    assert main(["export", "--ckpt", str(ckpt)]) == 0
    folder = ckpt.parent.parent / "policy-step2"
    state = json.loads((folder / tracking.TRAINING_STATE).read_text())
    assert state == {"global_step": 2, "epoch": 0, "weights": "average", "checkpoint": str(ckpt.resolve())}
    assert tracking.read_run_reference(folder) == tracking.read_run_reference(tracked_fit["policy"])
    for name in ("config.yaml", "manifest.json", "normalizer.json"):
        assert (folder / name).read_text() == (tracked_fit["policy"] / name).read_text(), name
    exported = DiffusionPolicy.from_pretrained(folder, inference=False).state_dict()
    final = DiffusionPolicy.from_pretrained(tracked_fit["policy"], inference=False).state_dict()
    assert exported.keys() == final.keys()
    assert all(torch.equal(exported[k], final[k]) for k in final), "last.ckpt holds the exported EMA weights"

    current = export_checkpoint(ckpt, out=folder.with_name("current"), weights="current")
    raw = DiffusionPolicy.from_pretrained(current, inference=False).state_dict()
    training_weights = torch.load(ckpt, weights_only=True)["current_model_state"]
    assert all(torch.equal(raw[k], training_weights[k]) for k in training_weights)


def test_evaluating_a_checkpoint_logs_at_its_step(tracked_fit: dict, tmp_path: Path) -> None:
    (ckpt,) = (tracked_fit["root"] / "runs").glob("*/*/checkpoints/last.ckpt")
    folder = export_checkpoint(ckpt, out=tmp_path / "policy")
    code = main(
        ["evaluate", "--ckpt", str(folder), "--task", "transport", "--trials", "1", "--max_steps", "3",
         "--level_names", "[L0]", "--video", "false", "--out", str(tmp_path / "evaluation")]
    )  # fmt: skip
    assert code == 0
    client = MlflowClient(tracked_fit["uri"])
    history = client.get_metric_history(tracked_fit["run_id"], "eval/transport/L0/reach")
    assert any(m.step == 2 for m in history)
    files = artifact_paths(client, tracked_fit["run_id"], "evaluation/transport/step-2")
    assert "evaluation/transport/step-2/results.json" in files


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_unreachable_tracking_server_fails_before_training(
    synthetic_shards: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    uri = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    code = main(
        ["fit", "--config", TRANSPORT, "--config", TINY, "--data.shards", str(synthetic_shards),
         "--trainer.max_epochs", "1", "--trainer.default_root_dir", str(tmp_path / "runs"),
         "--trainer.logger", logger_arg(uri, "unreachable")]
    )  # fmt: skip
    assert code == 2
    error = capsys.readouterr().err
    assert "unreachable" in error and uri in error and "Nothing was run" in error
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").rglob("*.ckpt"))


def test_default_store_is_a_sqlite_file_in_the_working_directory(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    assert tracking.default_tracking_uri() == f"sqlite:///{tmp_path / 'mlflow.db'}"
    tracking.check_tracking_uri(tracking.default_tracking_uri())  # no server needed
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:1")
    assert tracking.default_tracking_uri() == "http://127.0.0.1:1"
    with pytest.raises(tracking.TrackingError, match="unreachable"):
        tracking.check_tracking_uri("http://127.0.0.1:1", timeout=2)


def test_config_flattening_keeps_every_leaf() -> None:
    flat = tracking.flatten_params(
        {"model": {"init_args": {"cameras": ["fixed", "in_hand"], "lr": 1e-4}},
         "trainer": {"callbacks": [{"class_path": "A", "init_args": {"x": 1}}]}}
    )  # fmt: skip
    assert flat == {
        "model/init_args/cameras": "['fixed', 'in_hand']",
        "model/init_args/lr": "0.0001",
        "trainer/callbacks/0/class_path": "A",
        "trainer/callbacks/0/init_args/x": "1",
    }


def test_a_resumed_fit_logs_into_its_own_run_and_records_what_changed(tmp_path: Path) -> None:
    """MLflow refuses to change a parameter: the config of a fit resumed into its run (ckpt_path set, a
    longer max_epochs) keeps the first values and records the new ones as tags."""
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    run_id = client.create_run(client.create_experiment("resume")).info.run_id
    first = {"ckpt_path": "None", "trainer/max_epochs": "10", "model/init_args/lr": "0.0001"}
    assert tracking.log_params(client, run_id, first) == {}
    resumed = {**first, "ckpt_path": "runs/last.ckpt", "trainer/max_epochs": "20", "data/seed": "1"}
    changed = tracking.log_params(client, run_id, resumed)
    assert changed == {"ckpt_path": "runs/last.ckpt", "trainer/max_epochs": "20"}
    run = client.get_run(run_id)
    assert run.data.params == {**first, "data/seed": "1"}
    assert run.data.tags["cage.changed.ckpt_path"] == "runs/last.ckpt"
    assert run.data.tags["cage.changed.trainer/max_epochs"] == "20"
