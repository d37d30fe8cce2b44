"""`make bench`'s scripts keep working: each runs end to end on tiny policies and writes its table."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def run_script(name: str, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "argv", [name, *argv])
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # as `python benchmarks/<name>` has it: their helpers
    runpy.run_path(str(BENCHMARKS / name), run_name="__main__")


def test_latency_compares_the_official_way_with_ours_at_both_intervals(tmp_path, monkeypatch) -> None:
    run_script("latency.py", ["--smoke", "--repeats", "1", "--out", str(tmp_path)], monkeypatch)
    record = json.loads((tmp_path / "latency.json").read_text())
    keys = {"fp32, N=4", "fp32, N=1", "bf16, N=4", "bf16, N=1"}
    assert set(record["seconds"]["CAGE, official way"]) == keys
    assert set(record["ratios"]) >= {"CAGE ours / official way", "CAGE / DP (ours)"}
    assert all(v > 0 for by in record["seconds"].values() for v in by.values())
    assert "| CAGE, ours |" in (tmp_path / "latency.md").read_text()
    assert set(record["cpu_time_ratios"]) == set(record["ratios"])
    # bf16 with the weight copies against autocast alone: a bf16 row only.
    assert set(record["ratios"]["CAGE ours / ours, bf16 by autocast alone"]) == {"bf16, N=4", "bf16, N=1"}
    # The phases are parts of the call: each is timed, none counted twice ("the rest" is what is left).
    for setting in ("CAGE, official way", "CAGE, ours", "DP, ours"):
        for parts in record["phases_s"][setting].values():
            assert parts["encoder"] > 0 and parts["denoiser"] > 0
            assert parts["rest of the observation encoding"] >= 0 and parts["the rest"] >= 0
    steal = record["machine"]["cpu_steal"]
    assert steal is None or 0 <= steal <= 1


def test_the_phase_timer_leaves_the_policy_as_it_found_it(monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    latency = runpy.run_path(str(BENCHMARKS / "latency.py"))
    policy = latency["build_policies"](smoke=True)["CAGE"]
    obs = next(latency["observations"](policy, 1, seed=0))
    cpu = torch.device("cpu")
    convolutions = [m for m in policy.modules() if isinstance(m, torch.nn.Conv1d)]
    with latency["official_way"](policy):
        official = dict(policy.__dict__)
        assert all("forward" in conv.__dict__ for conv in convolutions)  # nn.Conv1d's own path
        with latency["phase_timer"](policy, cpu) as spent:
            policy.predict_action(obs)
        assert policy.__dict__ == official  # official_way's own encoder call is back in place
    assert spent["encoder"] > 0 and spent["denoiser"] > 0
    assert spent["observation encoding"] >= spent["encoder"]
    assert not {"image_tokens", "encode_observations", "predict_noise"} & set(policy.__dict__)
    assert convolutions and not any("forward" in conv.__dict__ for conv in convolutions)


def test_denoiser_compares_cage_convolutions_with_nn_conv1d(tmp_path, monkeypatch) -> None:
    run_script("denoiser.py", ["--smoke", "--repeats", "1", "--precision", "fp32", "bf16", "--out",
               str(tmp_path)], monkeypatch)  # fmt: skip
    record = json.loads((tmp_path / "denoiser_smoke.json").read_text())
    assert set(record["medians"]) == {"CAGE, fp32", "DP, fp32", "CAGE, bf16", "DP, bf16"}
    assert all(m[path]["ms"] > 0 for m in record["medians"].values() for path in ("nn.Conv1d", "cage"))
    assert "| CAGE, bf16 |" in (tmp_path / "denoiser_smoke.md").read_text()


def test_train_step_reports_time_and_what_the_average_holds(tmp_path, monkeypatch) -> None:
    run_script("train_step.py", ["--policy", "demo", "--batch", "2", "--steps", "1", "--out", str(tmp_path)],
               monkeypatch)  # fmt: skip
    record = json.loads((tmp_path / "train_step_demo_cpu_fp32.json").read_text())
    (step,) = record["records"]
    assert step["batch"] == 2 and step["samples_per_s"] > 0
    # Everything of the demo's CAGE trains (no frozen base): the average holds a copy of all of it.
    assert step["ema_own_gb"] == pytest.approx(step["trainable_gb"]) == pytest.approx(step["weights_gb"])


def test_data_loading_compares_the_data_module_with_per_window_decoding(tmp_path, monkeypatch) -> None:
    argv = ["--episodes", "2", "--frames", "12", "--image_size", "32", "--batch_size", "2", "--batches", "2",
            "--rounds", "2"]  # fmt: skip
    run_script("data_loading.py", [*argv, "--out", str(tmp_path)], monkeypatch)
    record = json.loads((tmp_path / "data_loading.json").read_text())
    assert [name.split(",")[0] for name in record["samples_per_s"]] == [
        "DemoDataModule", "DemoDataModule", "per-window decode", "raw JPEG decode"
    ]  # fmt: skip
    assert all(rate > 0 for rate in record["samples_per_s"].values())
    assert {name: len(rates) for name, rates in record["samples_per_s_by_round"].items()} == dict.fromkeys(
        record["samples_per_s"], 2
    )
    assert record["device_augmentation_ms_per_batch"] > 0
