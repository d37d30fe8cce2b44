"""The experiment registry and `cage study`: loading checks, resume, changed members, reports, and a
smoke study against a real MLflow server on loopback (queried through its REST API)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from cage.cli import main
from cage.constants import SIMULATOR_REVISION
from cage.study import RegistryError, StudyError, load_registry, run_study
from cage.study import registry as registry_module
from cage.study.report import report_study
from tests.conftest import ROOT, TINY

SMOKE_ARGS = [
    "--trainer.max_steps=2", "--trainer.limit_train_batches=2", "--trainer.limit_val_batches=1",
    "--trainer.check_val_every_n_epoch=1", "--trainer.num_sanity_val_steps=0",
    "--trainer.enable_checkpointing=false",
    "--trainer.callbacks=[]",
]  # fmt: skip


def write_registry(root: Path, experiments: str, studies: str, presets: str) -> Path:
    folder = root / "registry"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "experiments.yaml").write_text(experiments)
    (folder / "studies.yaml").write_text(studies)
    (folder / "presets.yaml").write_text(presets)
    return folder


def tiny_registry(root: Path, preset_args: list[str]) -> Path:
    """One member: the tiny CAGE on two generated Transport demonstrations at 32 px."""
    return write_registry(
        root,
        "transport/tiny:\n  task: transport\n  method: cage\n"
        f"  configs: [{ROOT / 'experiments/transport.yaml'}, {TINY}]\n"
        "  label: tiny CAGE\n",
        "tiny:\n  experiments: [transport/tiny]\n  levels: [L0, L1_cam]\n",
        f"smoke:\n  configs: {{cage: []}}\n  args: {json.dumps(preset_args)}\n"
        "  data: {episodes: 2, image_size: 32}\n"
        "  evaluation: {trials: 1, max_steps: 4, video: false, inference_interval: 2}\n",
    )


def pair_registry(root: Path) -> Path:
    """Two members, both the tiny CAGE (labels "tiny" and "tiny B"), in study ``pair`` at L0."""
    stack = f"[{ROOT / 'experiments/transport.yaml'}, {TINY}]"
    return write_registry(
        root,
        f"transport/tiny:\n  task: transport\n  method: cage\n  configs: {stack}\n  label: tiny\n"
        f"transport/tiny-b:\n  task: transport\n  method: cage\n  configs: {stack}\n  label: tiny B\n",
        "pair:\n  experiments: [transport/tiny, transport/tiny-b]\n  levels: [L0]\n",
        f"smoke:\n  configs: {{cage: []}}\n  args: {json.dumps(SMOKE_ARGS)}\n"
        "  data: {episodes: 2, image_size: 32}\n  evaluation: {trials: 1, max_steps: 4, video: false}\n",
    )


# Registry ------------------------------------------------------------------------------------------


def test_the_shipped_registry_loads_and_every_study_member_exists(monkeypatch: pytest.MonkeyPatch) -> None:
    registry = load_registry(ROOT / "registry")
    assert set(registry.studies) == {"ablations", "generalization", "obs-horizon", "geo-aug"}
    assert registry.study("ablations").experiments == (
        "transport/cage", "transport/cage-no-attn-unet", "transport/cage-no-perceiver",
        "transport/cage-no-dinov2", "transport/dp",
    )  # fmt: skip
    assert registry.study("ablations").levels == ("L0", "L1_bg", "L1_obj", "L1_cam")
    for preset in ("smoke", "cpu", "paper"):
        for study in registry.studies.values():
            for name in study.experiments:
                member = registry.member(name, registry.preset(preset), study.levels)
                assert all(p.is_file() for p in member.configs)
    # A fingerprint is a function of what shapes the result: another preset, another fingerprint.
    smoke = registry.member("transport/cage", registry.preset("smoke"), ("L0",))
    cpu = registry.member("transport/cage", registry.preset("cpu"), ("L0",))
    assert smoke.fingerprint != cpu.fingerprint
    assert (
        smoke.fingerprint == registry.member("transport/cage", registry.preset("smoke"), ("L0",)).fingerprint
    )
    # Another simulator revision, other success rates: a finished member is not reused across one.
    monkeypatch.setattr(registry_module, "SIMULATOR_REVISION", SIMULATOR_REVISION + 1)
    revised = registry.member("transport/cage", registry.preset("smoke"), ("L0",))
    assert smoke.fingerprint != revised.fingerprint
    monkeypatch.undo()
    # Demonstrations of another expert revision likewise (the data's check comes later than the skip).
    from cage.sim.experts import TransportExpert

    monkeypatch.setattr(TransportExpert, "revision", TransportExpert.revision + 1)
    assert (
        registry.member("transport/cage", registry.preset("smoke"), ("L0",)).fingerprint != smoke.fingerprint
    )
    monkeypatch.undo()
    # The experts of the time before fingerprints covered them leave those fingerprints as they were.
    assert (
        registry_module._expert_revision("transport")
        == registry_module.FINGERPRINTS_BEFORE_EXPERTS["transport"]
    )
    # RISE-lite is evaluated with RISE's ensemble (all T_a steps, newer chunks weighing more).
    # RISE's weighs a chunk exp(-0.01 * its age in steps): k per chunk follows the prediction interval.
    for preset, k in (("paper", -0.04), ("cpu", -0.01)):
        member = registry.member("transport/rise-lite", registry.preset(preset), ("L0",))
        assert member.ensemble == {"ensemble_horizon": 20, "ensemble_k": k}
    assert registry.member("transport/cage", registry.preset("cpu"), ("L0",)).ensemble == {}
    # The paper preset selects checkpoints by closed-loop success in each experiment's own task.
    paper = registry.preset("paper")
    assert registry.member("dumping/cage", paper, ("L0",)).configs[-1].name == "closed_loop_dumping.yaml"
    assert registry.member("transport/cage", paper, ("L0",)).configs[-1].name == "closed_loop.yaml"


def test_a_preset_selecting_by_another_tasks_success_is_refused(tmp_path: Path) -> None:
    selection = ROOT / "experiments" / "selection" / "closed_loop.yaml"  # Transport's
    folder = write_registry(
        tmp_path,
        f"dumping/tiny:\n  task: dumping\n  method: cage\n  configs: [{TINY}]\n",
        "",
        f"paper:\n  configs: {{cage: [{selection}]}}\n",
    )
    registry = load_registry(folder)
    message = r"preset 'paper' selects checkpoints of .*'dumping/tiny' \(task dumping\) by .* in transport"
    with pytest.raises(RegistryError, match=message):
        registry.member("dumping/tiny", registry.preset("paper"), ("L0",))
    broken = tmp_path / "broken.yaml"
    broken.write_text("trainer: [unclosed\n")
    folder = write_registry(
        tmp_path / "second",
        f"dumping/tiny:\n  task: dumping\n  method: cage\n  configs: [{TINY}]\n",
        "",
        f"paper:\n  configs: {{cage: [{broken}]}}\n",
    )
    with pytest.raises(RegistryError, match=r"broken.yaml: not valid YAML"):
        load_registry(folder).member("dumping/tiny", load_registry(folder).preset("paper"), ("L0",))


ENTRY = "a:\n  task: transport\n  method: cage\n  configs: []\n"


@pytest.mark.parametrize(
    ("experiments", "studies", "message"),
    [
        (
            ENTRY.replace("[]", "[experiments/missing.yaml]"),
            "",
            "config 'experiments/missing.yaml' not found",
        ),
        (ENTRY + ENTRY.replace("cage", "dp"), "", "line 5: duplicate name 'a'"),
        (ENTRY + "  lable: typo\n", "", "unknown field(s) ['lable']"),
        (ENTRY.replace("cage", "act"), "", "'act' is not one of"),
        (ENTRY, "s:\n  experiments: [b]\n  levels: [L0]\n", "unknown experiment(s) ['b']"),
        (
            ENTRY + "  evaluation: {ensemble_k: [0.1, 0.1]}\n",
            "",
            "field 'evaluation': k must be one float or 3",
        ),
        (ENTRY + "  evaluation: {ensemble_horizon: 0}\n", "", "field 'evaluation': horizon must be >= 1"),
        (
            ENTRY + "  evaluation: {ensemble_k: 0.1, ensemble_k_per_step: -0.01}\n",
            "",
            "give ensemble_k or ensemble_k_per_step, not both",
        ),
        (
            ENTRY + "  evaluation: {ensemble_k_per_step: [1, 2]}\n",
            "",
            "ensemble_k_per_step': expected one number",
        ),
        (ENTRY + "  evaluation: {trials: 0}\n", "", "field 'evaluation.trials': expected an integer >= 1"),
    ],
)
def test_bad_registry_entries_are_one_clear_error(
    tmp_path: Path, experiments: str, studies: str, message: str
) -> None:
    folder = write_registry(tmp_path, experiments, studies, "")
    with pytest.raises(RegistryError) as error:
        load_registry(folder)
    assert message in str(error.value)
    assert str(folder) in str(error.value)  # names the file


def resolved_model(configs: tuple[Path, ...], capsys: pytest.CaptureFixture) -> tuple[dict, dict]:
    """The model and data sections `cage fit` would run with for a config stack (``--print_config``)."""
    import yaml

    with pytest.raises(SystemExit) as stop:
        main(["fit", *(f"--config={p}" for p in configs), "--print_config"])
    assert stop.value.code in (0, None)
    config = yaml.safe_load(capsys.readouterr().out)
    return config["model"], config["data"]


def test_the_cpu_preset_trains_make_demos_cage_and_keeps_each_ablations_box(
    capsys: pytest.CaptureFixture,
) -> None:
    registry = load_registry(ROOT / "registry")
    cpu = registry.preset("cpu")
    boxes = {}
    for name in ("transport/cage", "transport/cage-no-attn-unet", "transport/cage-no-perceiver",
                 "transport/cage-no-dinov2", "transport/cage-obs-horizon-8", "transport/dp"):  # fmt: skip
        member = registry.member(name, cpu, ("L0",))
        assert member.inference_interval == 1  # a prediction every control step, as make demo
        model, data = resolved_model(member.configs, capsys)
        args = model["init_args"]
        assert data["batch_size"] == 32 and args["lr"] == 1.5e-3  # make demo's budget for every member
        boxes[name] = (
            model["class_path"].rsplit(".", 1)[-1], args["encoder"], args.get("resnet"),
            args.get("compressor"), args.get("denoiser"), args["obs_horizon"],
        )  # fmt: skip
    assert boxes == {
        "transport/cage": ("CAGE", "cnn", "resnet18", "causal_perceiver", "attn_unet", 2),
        "transport/cage-no-attn-unet": ("CAGE", "cnn", "resnet18", "causal_perceiver", "film_unet", 2),
        "transport/cage-no-perceiver": ("CAGE", "cnn", "resnet18", "average", "film_unet", 2),
        # the keypoint CNN stands in for DINOv2 here: the ablation's ResNet comes back (at CPU size)
        "transport/cage-no-dinov2": ("CAGE", "resnet", "resnet18", "average", "film_unet", 2),
        "transport/cage-obs-horizon-8": ("CAGE", "cnn", "resnet18", "causal_perceiver", "attn_unet", 8),
        "transport/dp": ("DP", "cnn", "resnet18", None, None, 2),
    }
    # Presets without an interval keep evaluate's default (the official 4).
    assert registry.member("transport/cage", registry.preset("smoke"), ("L0",)).inference_interval == 4


@pytest.mark.parametrize(
    ("preset", "message"),
    [
        ("  experiment_configs: {transport/nope: []}\n", "'experiment_configs': unknown experiment(s)"),
        ("  experiment_configs: {a: [missing.yaml]}\n", "configs.a': config 'missing.yaml' not found"),
        ("  evaluation: {inference_interval: 0}\n", "inference_interval': expected an integer >= 1"),
        ("  evaluation: {inference_interval: 2.5}\n", "inference_interval': expected an integer >= 1"),
        ("  evaluation: {trials: 0}\n", "'evaluation.trials': expected an integer >= 1, got 0"),
        ("  evaluation: {max_steps: -5}\n", "'evaluation.max_steps': expected an integer >= 1, got -5"),
        ("  data: {episodes: 2.5}\n", "'data.episodes': expected an integer >= 1, got 2.5"),
    ],
)  # fmt: skip
def test_bad_preset_entries_are_one_clear_error(tmp_path: Path, preset: str, message: str) -> None:
    folder = write_registry(tmp_path, ENTRY, "", "p:\n  configs: {cage: []}\n" + preset)
    with pytest.raises(RegistryError) as error:
        load_registry(folder)
    assert message in str(error.value) and str(folder / "presets.yaml") in str(error.value)


@pytest.mark.parametrize(
    ("study", "message"),
    [
        ("levels: [L0, LO]", r"'levels': \['LO'\] not in the levels 'default' of experiment 'transport/tiny"),
        ("levels: [L0]\n  stages: [reach, drpo]", r"'stages': \['drpo'\] are not stages of task 'transport'"),
    ],
)  # fmt: skip
def test_a_study_naming_a_level_or_stage_its_members_lack_fails_before_any_data_or_training(
    tmp_path: Path, study: str, message: str
) -> None:
    folder = tiny_registry(tmp_path, SMOKE_ARGS)
    (folder / "studies.yaml").write_text(f"tiny:\n  experiments: [transport/tiny]\n  {study}\n")
    with pytest.raises(StudyError, match=message):
        run_study("tiny", "smoke", registry=folder, out=tmp_path / "out", data_root=tmp_path / "data",
                  tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")  # fmt: skip
    assert not (tmp_path / "data").exists() and not (tmp_path / "out").exists()


def test_experiment_configs_compose_last_and_shape_the_fingerprint(tmp_path: Path) -> None:
    extra = tmp_path / "extra.yaml"
    extra.write_text("model:\n  init_args:\n    obs_horizon: 8\n")
    method = tmp_path / "method.yaml"
    method.write_text("model:\n  init_args:\n    obs_horizon: 2\n")
    presets = f"plain:\n  configs: {{cage: [{method}]}}\n"
    folder = write_registry(
        tmp_path,
        f"a:\n  task: transport\n  method: cage\n  configs: [{TINY}]\n",
        "",
        presets + f"extra:\n  configs: {{cage: [{method}]}}\n  experiment_configs: {{a: [{extra}]}}\n",
    )
    registry = load_registry(folder)
    plain, with_extra = (registry.member("a", registry.preset(p), ("L0",)) for p in ("plain", "extra"))
    assert plain.configs == (Path(TINY), method) and with_extra.configs == (Path(TINY), method, extra)
    assert plain.fingerprint != with_extra.fingerprint

    # What a config sets shapes the fingerprint, not how it is written: a study's finished members stay
    # finished when a comment is edited or keys are reordered, and not when a value changes.
    method.write_text("# T_o: the paper's is 4\nmodel:\n  init_args: {obs_horizon: 2}  # make demo's\n")
    assert registry.member("a", registry.preset("plain"), ("L0",)).fingerprint == plain.fingerprint
    method.write_text("model:\n  init_args:\n    obs_horizon: 3\n")
    assert registry.member("a", registry.preset("plain"), ("L0",)).fingerprint != plain.fingerprint


def test_an_edit_to_a_users_levels_file_changes_the_members_of_its_levels(tmp_path: Path) -> None:
    default = (ROOT / "cage/sim/levels/default.yaml").read_text()
    levels = tmp_path / "levels.yaml"
    levels.write_text(default)
    folder = write_registry(
        tmp_path,
        f"a:\n  task: transport\n  method: cage\n  configs: [{TINY}]\n  evaluation: {{levels: {levels}}}\n",
        "",
        "plain:\n  configs: {cage: []}\n",
    )
    registry = load_registry(folder)
    before = registry.member("a", registry.preset("plain"), ("L0", "L1_bg")).fingerprint
    levels.write_text(default.replace("# `base` is", "# edited: `base` is"))  # a comment: the same levels
    assert registry.member("a", registry.preset("plain"), ("L0", "L1_bg")).fingerprint == before
    levels.write_text(default.replace("size: 0.06, rgba: [0.95", "size: 0.05, rgba: [0.95"))  # L1_obj
    assert registry.member("a", registry.preset("plain"), ("L0", "L1_bg")).fingerprint == before
    levels.write_text(default.replace("texture: white_leather", "texture: wood"))
    assert registry.member("a", registry.preset("plain"), ("L0", "L1_bg")).fingerprint != before


def test_unknown_study_lists_the_known_ones(capsys: pytest.CaptureFixture) -> None:
    assert main(["study", "run", "ablation", "--registry", str(ROOT / "registry")]) == 2
    error = capsys.readouterr().err
    assert "unknown study 'ablation'" in error and "ablations, generalization, obs-horizon, geo-aug" in error


def test_study_list_shows_members_and_presets(capsys: pytest.CaptureFixture) -> None:
    assert main(["study", "list", "--registry", str(ROOT / "registry")]) == 0
    out = capsys.readouterr().out
    assert (
        "transport/cage-no-perceiver" in out
        and "smoke" in out
        and "experiments/ablations/no_dinov2.yaml" in out
    )
    # One name a line, in table order: what launch/study.sbatch picks its array task's member from.
    assert main(["study", "members", "obs-horizon", "--registry", str(ROOT / "registry")]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "transport/cage-obs-horizon-2",
        "transport/cage",
        "transport/cage-obs-horizon-8",
    ]


# Running, resuming, reporting ----------------------------------------------------------------------


def test_study_resumes_and_refuses_a_changed_member_unless_forced(tmp_path: Path, monkeypatch) -> None:
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    common = {"out": tmp_path / "out", "data_root": tmp_path / "data", "tracking_uri": uri}
    registry = tiny_registry(tmp_path, SMOKE_ARGS)
    (first,) = run_study("tiny", "smoke", registry=registry, **common)
    assert first.trained
    results = json.loads((tmp_path / "out/tiny/smoke/transport_tiny/evaluation/results.json").read_text())
    assert results["settings"]["rollout"]["inference_interval"] == 2  # the preset's, not evaluate's 4
    (again,) = run_study("tiny", "smoke", registry=registry, **common)
    assert not again.trained and again.run_id == first.run_id  # finished: skipped, nothing retrained

    registry = tiny_registry(tmp_path, [*SMOKE_ARGS, "--model.init_args.lr=0.001"])
    revision = rf"the simulator's revision \(now {SIMULATOR_REVISION}\)"
    with pytest.raises(StudyError, match=f"changed since they ran: transport/tiny.*{revision}.*--force"):
        run_study("tiny", "smoke", registry=registry, **common)
    # A forced retrain that fails (here at once) leaves the finished run in place and in the report.
    client = MlflowClient(uri)
    with monkeypatch.context() as patch:
        patch.setattr(
            "cage.study.runner._run_member", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("oom"))
        )
        with pytest.raises(RuntimeError, match="oom"):
            run_study("tiny", "smoke", registry=registry, force=True, **common)
    assert client.get_run(first.run_id).data.tags["cage.status"] == "done"
    report_study("tiny", "smoke", out=tmp_path / "out", tracking_uri=uri)
    table = (tmp_path / "out" / "tiny" / "smoke" / "report" / "table.csv").read_text().splitlines()
    assert len(table) == 1 + 2 * 3 and all(first.run_id in row for row in table[1:])

    # A run cut off while it was evaluating, which an older cage had let Lightning end FINISHED.
    first_run = client.get_run(first.run_id)
    cut = client.create_run(first_run.info.experiment_id, tags={
        "mlflow.parentRunId": first_run.data.tags["mlflow.parentRunId"], "cage.member": "transport/tiny",
        "cage.seed": "42", "cage.status": "evaluating",
    }).info.run_id  # fmt: skip
    client.set_terminated(cut, status="FINISHED")
    (forced,) = run_study("tiny", "smoke", registry=registry, force=True, **common)
    assert forced.trained and forced.run_id != first.run_id
    assert (
        client.get_run(cut).info.status == "KILLED"
        and client.get_run(cut).data.tags["cage.status"] == "failed"
    )

    assert client.get_run(first.run_id).data.tags["cage.status"] == "superseded"
    assert client.get_run(forced.run_id).data.params["model/init_args/lr"] == "0.001"
    table = (tmp_path / "out" / "tiny" / "smoke" / "report" / "table.csv").read_text().splitlines()
    assert table[0] == "task,member,label,run_id,seed,level,stage,success_rate"
    assert len(table) == 1 + 2 * 3  # one member x 2 levels x 3 stages: the superseded run is not in it
    assert all(forced.run_id in row for row in table[1:])


def test_members_side_by_side_file_under_one_parent_and_the_table_says_what_is_missing(
    tmp_path: Path, monkeypatch
) -> None:
    """Two processes running a share each (`--members`), the second starting before the first's parent
    run was visible: both land under one parent, and the table fills in as members finish."""
    from mlflow import MlflowClient

    import cage.study.runner as runner

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    common = {"out": tmp_path / "out", "data_root": tmp_path / "data", "tracking_uri": uri}
    registry = pair_registry(tmp_path)
    with pytest.raises(StudyError, match="its members: transport/tiny, transport/tiny-b"):
        run_study("pair", "smoke", registry=registry, members=["transport/tiny-c"], **common)

    (second,) = run_study("pair", "smoke", registry=registry, members=["transport/tiny-b"], **common)
    assert second.name == "transport/tiny-b" and second.trained
    table = tmp_path / "out" / "pair" / "smoke" / "report" / "table.md"
    assert "Not finished yet: transport/tiny." in table.read_text() and "| tiny B |" in table.read_text()

    real_find_parent, calls = runner.find_parent, []

    def not_there_yet(*args):  # the other process's parent run is not visible at the first look
        calls.append(args)
        return None if len(calls) == 1 else real_find_parent(*args)

    monkeypatch.setattr(runner, "find_parent", not_there_yet)
    (first,) = run_study("pair", "smoke", registry=registry, members=["transport/tiny"], **common)
    assert first.name == "transport/tiny" and first.trained and len(calls) == 1

    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name("study/pair").experiment_id
    parents = client.search_runs([experiment], filter_string="tags.`cage.role` = 'study'")
    assert len(parents) == 1  # the second process deleted its own parent run and filed under the first
    children = client.search_runs(
        [experiment], filter_string=f"tags.`mlflow.parentRunId` = '{parents[0].info.run_id}'"
    )
    assert {run.info.run_id for run in children} == {first.run_id, second.run_id}
    markdown = table.read_text()
    assert "| tiny |" in markdown and "| tiny B |" in markdown and "Not finished" not in markdown


def test_the_study_run_ends_with_the_last_side_by_side_share(tmp_path: Path, monkeypatch) -> None:
    """A share that ends while another process's member is still evaluating leaves the parent RUNNING;
    the last share to end sets it, FAILED while a member's newest run failed, else FINISHED."""
    from mlflow import MlflowClient

    import cage.evaluation

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    common = {"out": tmp_path / "out", "data_root": tmp_path / "data", "tracking_uri": uri}
    registry = pair_registry(tmp_path)
    client = MlflowClient(uri)

    def parent_status() -> str:
        experiment = client.get_experiment_by_name("study/pair").experiment_id
        (parent,) = client.search_runs([experiment], filter_string="tags.`cage.role` = 'study'")
        return parent.info.status

    def member_status(member: str) -> str:
        experiment = client.get_experiment_by_name("study/pair").experiment_id
        (run,) = client.search_runs([experiment], filter_string=f"tags.`cage.member` = '{member}'")
        return run.info.status

    real_evaluate, seen = cage.evaluation.evaluate, []

    def out_of_memory(args):
        raise RuntimeError("oom")

    def other_share_ends_meanwhile(*args, **kwargs):  # transport/tiny is evaluating: tiny-b's share runs
        seen.append(member_status("transport/tiny"))  # not FINISHED by the fit's end: not evaluated yet
        with monkeypatch.context() as patch:
            patch.setattr("cage.training.CageCLI", out_of_memory)
            with pytest.raises(RuntimeError, match="oom"):
                run_study("pair", "smoke", registry=registry, members=["transport/tiny-b"], **common)
        seen.append(parent_status())
        return real_evaluate(*args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(cage.evaluation, "evaluate", other_share_ends_meanwhile)
        run_study("pair", "smoke", registry=registry, members=["transport/tiny"], **common)
    assert seen == [
        "RUNNING",
        "RUNNING",
    ]  # the failed share did not end the study under the member evaluating
    assert parent_status() == "FAILED" and member_status("transport/tiny") == "FINISHED"
    run_study("pair", "smoke", registry=registry, members=["transport/tiny-b"], **common)
    assert parent_status() == "FINISHED"


def test_seeds_train_replicates_that_the_report_averages(tmp_path: Path) -> None:
    """``seeds``: one run per seed, tagged and foldered apart; seeds already finished are skipped (a run
    without a seed tag counts as its configs' seed, 42 here); another process's live seed is left alone;
    the table shows each member's mean and standard deviation, the CSV every run; a changed member is
    refused at a new seed too, and forced, its old seeds leave the table."""
    from mlflow import MlflowClient

    from cage.study.report import TaskTable

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    common = {"out": tmp_path / "out", "data_root": tmp_path / "data", "tracking_uri": uri}
    registry = tiny_registry(tmp_path, SMOKE_ARGS)
    client = MlflowClient(uri)
    with pytest.raises(StudyError, match="seeds must be distinct integers, got \\[1, 1\\]"):
        run_study("tiny", "smoke", registry=registry, seeds=[1, 1], **common)

    (default,) = run_study("tiny", "smoke", registry=registry, **common)
    assert client.get_run(default.run_id).data.tags["cage.seed"] == "42"  # transport.yaml's seed_everything
    client.delete_tag(default.run_id, "cage.seed")  # as a run made before studies had seeds
    parent = client.get_run(default.run_id).data.tags["mlflow.parentRunId"]
    live = client.create_run(  # another process training seed 8 right now
        client.get_run(parent).info.experiment_id,
        tags={"mlflow.parentRunId": parent, "cage.member": "transport/tiny", "cage.seed": "8",
              "cage.status": "training"},
    ).info.run_id  # fmt: skip

    outcomes = run_study("tiny", "smoke", registry=registry, seeds=[42, 7], **common)
    assert [(o.seed, o.trained) for o in outcomes] == [(42, False), (7, True)]
    assert outcomes[0].run_id == default.run_id
    seven = client.get_run(outcomes[1].run_id).data
    assert seven.tags["cage.seed"] == "7" and seven.params["seed_everything"] == "7"
    assert (tmp_path / "out/tiny/smoke/transport_tiny/seed-7/evaluation/results.json").is_file()
    assert client.get_run(live).info.status == "RUNNING"  # not taken for an interrupted run of seed 7
    assert client.get_run(parent).info.status == "RUNNING"  # ends with the share training seed 8

    report = tmp_path / "out" / "tiny" / "smoke" / "report"
    rows = (report / "table.csv").read_text().splitlines()
    assert rows[0] == "task,member,label,run_id,seed,level,stage,success_rate"
    assert len(rows) == 1 + 2 * 2 * 3  # two runs x two levels x three stages
    assert {row.split(",")[4] for row in rows[1:]} == {"42", "7"}  # the untagged run got its seed's tag
    markdown = (report / "table.md").read_text()
    assert "Mean ± standard deviation" in markdown and "| tiny CAGE, seeds 7, 42 |" in markdown
    assert markdown.count(" ± ") == 1 + 2 * 3  # the note, and every cell of the one row

    # Changed is changed whichever seeds are asked for; forced, its other seeds' runs leave the table.
    registry = tiny_registry(tmp_path, [*SMOKE_ARGS, "--model.init_args.lr=0.001"])
    with pytest.raises(StudyError, match="changed since they ran: transport/tiny"):
        run_study("tiny", "smoke", registry=registry, seeds=[9], **common)
    (nine,) = run_study("tiny", "smoke", registry=registry, seeds=[9], force=True, **common)
    assert {client.get_run(r.run_id).data.tags["cage.status"] for r in outcomes} == {"superseded"}
    rows = (report / "table.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3 and all(f",{nine.run_id},9," in row for row in rows[1:])

    table = TaskTable("transport", ["L0"], ["reach"], runs={"m": [("0", "a"), ("1", "b"), ("2", "c")]})
    table.rates["m"] = [{("L0", "reach"): r} for r in (1.0, 0.0, 0.5)]
    assert table.cell("m", "L0", "reach") == (0.5, 0.5)  # mean, sample standard deviation
    table.rates["m"] = [{("L0", "reach"): None}, {("L0", "reach"): 0.25}, {("L0", "reach"): None}]
    assert table.cell("m", "L0", "reach") == (0.25, None)  # one run evaluated it


@pytest.mark.parametrize(
    ("task", "seeds", "expected"),
    [
        (1, "", ["--members", "[transport/b]"]),
        (4, "42 0 1", ["--members", "[transport/b]", "--seeds", "[0]"]),  # member 4 // 3, seed 4 % 3
        (0, "42 0 1", ["--members", "[transport/a]", "--seeds", "[42]"]),
        (6, "42 0 1", None),  # past the last member's seeds
    ],
)
def test_the_slurm_array_task_picks_its_member_and_seed(
    tmp_path: Path, task: int, seeds: str, expected: list[str] | None
) -> None:
    """launch/study.sbatch: array task i runs member i // len(SEEDS) at seed i % len(SEEDS)."""
    cage = tmp_path / ".venv" / "bin" / "cage"
    cage.parent.mkdir(parents=True)
    cage.write_text(
        "#!/usr/bin/env bash\n"
        'if [[ $2 == members ]]; then printf "transport/a\\ntransport/b\\n"; else printf "%s\\n" "$@"; fi\n'
    )
    cage.chmod(0o755)
    env = {
        **os.environ,
        "SLURM_ARRAY_TASK_ID": str(task),
        "SEEDS": seeds,
        "MLFLOW_TRACKING_URI": "http://h:1",
    }
    done = subprocess.run(
        ["bash", str(ROOT / "launch" / "study.sbatch"), "ablations", "paper"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    if expected is None:
        assert done.returncode == 2 and "fewer members" in done.stderr
        return
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:-1] == ["study", "run", "ablations", "--preset", "paper", *expected]


def test_a_member_trains_on_one_device_whatever_its_preset_asks(tmp_path: Path, monkeypatch) -> None:
    """Lightning's DDP would start each other rank by running `cage study run` again: a member's fit gets
    one device, after everything else on its command line."""
    launched = []

    class Launched(Exception):
        pass

    def fake_cli(args):
        launched.append(args)
        raise Launched

    monkeypatch.setattr("cage.training.CageCLI", fake_cli)
    registry = tiny_registry(tmp_path, [*SMOKE_ARGS, "--trainer.devices=4", "--trainer.num_nodes=2"])
    with pytest.raises(Launched):
        run_study(
            "tiny", "smoke", registry=registry, out=tmp_path / "out", data_root=tmp_path / "data",
            tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}",
        )  # fmt: skip
    (args,) = launched
    devices = [a for a in args if a.startswith(("--trainer.devices", "--trainer.num_nodes"))]
    assert devices[-2:] == ["--trainer.devices=1", "--trainer.num_nodes=1"] and args[-2:] == devices[-2:]


def test_side_by_side_members_generate_a_tasks_demonstrations_once(tmp_path: Path, monkeypatch) -> None:
    """Members started together wait for the one generating their task's data instead of writing it too."""
    import shutil
    import threading

    from cage.data.sources.sim import generated_source
    from cage.data.sources.synthetic import write_synthetic
    from cage.study.registry import Preset
    from cage.study.runner import ensure_data

    source = tmp_path / "made"
    write_synthetic(str(source), episodes=2, frames=6, image_size=32)
    with_source(source / "manifest.json", generated_source("transport", 32))
    generated = []

    def slow_generate(task, episodes, out, workers, image_size):
        generated.append(out)
        time.sleep(1.0)  # long enough for the other member to look for the data meanwhile
        shutil.copytree(source, out)

    monkeypatch.setattr("cage.data.sources.sim.generate", slow_generate)
    preset = Preset("tiny", "", {}, episodes=2, image_size=32)
    folders, errors = [], []

    def member() -> None:
        try:
            folders.append(ensure_data("transport", preset, tmp_path / "data"))
        except Exception as error:  # noqa: BLE001 (reported below)
            errors.append(error)

    threads = [threading.Thread(target=member) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not errors and len(generated) == 1
    assert folders == [tmp_path / "data" / "tiny" / "transport"] * 2


def with_source(manifest: Path, source: dict | None) -> None:
    """Give a written manifest another ``source`` (None: none, as sets written before cage recorded one)."""
    content = {k: v for k, v in json.loads(manifest.read_text()).items() if k != "source"}
    manifest.write_text(json.dumps(content if source is None else {**content, "source": source}))


def test_a_study_does_not_train_on_demonstrations_an_older_expert_wrote(tmp_path: Path, monkeypatch) -> None:
    """A task's data folder is reused only when its manifest names this cage's expert and revision."""
    from cage.data.sources.sim import generated_source
    from cage.data.sources.synthetic import write_synthetic
    from cage.sim.experts.transport import TransportExpert
    from cage.study.registry import Preset
    from cage.study.runner import ensure_data

    def no_generation(*args, **kwargs):
        raise AssertionError("an existing set is never regenerated or overwritten")

    monkeypatch.setattr("cage.data.sources.sim.generate", no_generation)
    preset = Preset("tiny", "", {}, episodes=2, image_size=32)
    folder = tmp_path / "data" / "tiny" / "transport"
    write_synthetic(str(folder), episodes=2, frames=6, image_size=32)
    current = generated_source("transport", 32)
    with_source(folder / "manifest.json", current)
    assert ensure_data("transport", preset, tmp_path / "data") == folder

    revision = TransportExpert.revision
    for source, message in [
        (None, "no field 'source' .*written before cage recorded"),
        ({**current, "expert_revision": revision - 1}, f"field 'source.expert_revision' is {revision - 1}"),
        ({**current, "task": "dumping"}, "field 'source.task' is 'dumping'"),
    ]:
        with_source(folder / "manifest.json", source)
        written = {p.name: p.read_bytes() for p in folder.iterdir()}
        with pytest.raises(
            StudyError, match=rf"manifest.json: {message}.* TransportExpert revision {revision}; remove"
        ):
            ensure_data("transport", preset, tmp_path / "data")
        assert {p.name: p.read_bytes() for p in folder.iterdir()} == written, (
            "nothing already written is lost"
        )


# A real MLflow server ------------------------------------------------------------------------------


@pytest.fixture
def mlflow_server(tmp_path: Path):
    """``mlflow server`` on 127.0.0.1 with a sqlite store in a temp dir; stopped by PID afterwards."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    log = open(tmp_path / "server.log", "wb")  # noqa: SIM115 (closed below)
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
         "--workers", "1", "--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}",
         "--artifacts-destination", str(tmp_path / "artifacts")],
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        # Tracking needs no job runner (GenAI jobs: several worker processes otherwise).
        env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"mlflow server did not start: {(tmp_path / 'server.log').read_text()[-2000:]}")
            time.sleep(0.5)
        yield url
    finally:
        os.killpg(server.pid, signal.SIGTERM)  # the server and its workers: one process group
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(server.pid, signal.SIGKILL)  # whatever of the group outlived the leader
        except ProcessLookupError:
            pass
        server.wait()
        log.close()


def rest(url: str, endpoint: str, **query) -> dict:
    params = urllib.parse.urlencode(query)
    with urllib.request.urlopen(f"{url}/api/2.0/mlflow/{endpoint}?{params}", timeout=30) as response:
        return json.loads(response.read())


def rest_post(url: str, endpoint: str, body: dict) -> dict:
    request = urllib.request.Request(
        f"{url}/api/2.0/mlflow/{endpoint}",
        data=json.dumps(body).encode(),
        headers={"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.loads(response.read())


def test_smoke_ablation_study_against_a_real_server(mlflow_server: str, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", mlflow_server)
    code = main(["study", "run", "ablations", "--preset", "smoke", "--registry", str(ROOT / "registry"),
                 "--out", str(tmp_path / "out"), "--data_root", str(tmp_path / "data")])  # fmt: skip
    assert code == 0

    experiment = rest(mlflow_server, "experiments/get-by-name", experiment_name="study/ablations")[
        "experiment"
    ]
    search = {"experiment_ids": [experiment["experiment_id"]]}
    (parent,) = rest_post(mlflow_server, "runs/search", {**search, "filter": "tags.`cage.role` = 'study'"})[
        "runs"
    ]
    parent_id = parent["info"]["run_id"]
    assert parent["info"]["status"] == "FINISHED"
    children = rest_post(
        mlflow_server, "runs/search", {**search, "filter": f"tags.`mlflow.parentRunId` = '{parent_id}'"}
    )
    tags = [{t["key"]: t["value"] for t in run["data"]["tags"]} for run in children["runs"]]
    members = {
        "transport/cage",
        "transport/cage-no-attn-unet",
        "transport/cage-no-perceiver",
        "transport/cage-no-dinov2",
        "transport/dp",
    }
    assert {t["cage.member"] for t in tags} == members
    assert all(t["cage.status"] == "done" and t["cage.preset"] == "smoke" for t in tags)
    for run in children["runs"]:
        metrics = {m["key"] for m in run["data"]["metrics"]}
        expected = {
            f"eval/transport/{lvl}/{s}"
            for lvl in ("L0", "L1_bg", "L1_obj", "L1_cam")
            for s in ("reach", "grasp", "drop")
        }
        assert expected <= metrics and "train/loss" in metrics and "val/loss" in metrics
    report = rest(mlflow_server, "artifacts/list", run_id=parent_id, path="report")
    assert {f["path"] for f in report["files"]} == {"report/table.md", "report/table.csv", "report/table.png"}
    models = rest(mlflow_server, "registered-models/search")["registered_models"]
    # Registered per preset: a smoke run never takes `best` from a paper run of the same experiment.
    assert {"transport.cage.smoke", "transport.dp.smoke"} <= {m["name"] for m in models}
    assert not {"transport.cage", "transport.dp"} & {m["name"] for m in models}

    # The table comes back from MLflow alone, without the outputs folder.
    code = main(["study", "report", "ablations", "--preset", "smoke", "--out", str(tmp_path / "again")])
    assert code == 0
    markdown = (tmp_path / "again" / "ablations" / "smoke" / "report" / "table.md").read_text()
    for label in ("CAGE (ours)", "- Attn-UNet", "- Causal Obs. Perceiver", "- DINOv2", "DP"):
        assert f"| {label} |" in markdown
    assert "L1_cam drop" in markdown
    assert "Preset: every code path in seconds per member" in markdown  # what the rows hold at this preset


def test_the_table_averages_only_the_seeds_of_a_members_newest_config(tmp_path: Path) -> None:
    """A forced retrain cut off after seed 0 of [0, 1]: seed 1's finished run is the old config's, and
    averaging it with the new seed 0 would be a mean over two configs."""
    from mlflow import MlflowClient

    from cage.study.report import study_tables

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.create_experiment("study/tiny")
    parent = client.create_run(experiment, tags={
        "cage.role": "study", "cage.members": "transport/tiny", "cage.levels": "L0", "cage.stages": "reach",
    })  # fmt: skip
    made = {}
    for fingerprint, seed, rate in (("old", "0", 0.2), ("old", "1", 0.4), ("new", "0", 0.9)):
        run = client.create_run(experiment, tags={
            "mlflow.parentRunId": parent.info.run_id, "cage.member": "transport/tiny", "cage.seed": seed,
            "cage.status": "done", "cage.fingerprint": fingerprint, "cage.task": "transport",
            "cage.stages": "reach",
        }).info.run_id  # fmt: skip
        client.log_metric(run, "eval/transport/L0/reach", rate)
        made[fingerprint, seed] = run
        time.sleep(0.01)  # start times in this order
    client.set_tag(made["old", "0"], "cage.status", "superseded")  # the runner does once seed 0 retrained
    (table,) = study_tables(client, experiment, client.get_run(parent.info.run_id))
    assert table.runs["transport/tiny"] == [("0", made["new", "0"])]
    assert table.cell("transport/tiny", "L0", "reach")[0] == pytest.approx(0.9)
