"""`cage describe`: parameter parity with the official CAGE code (REFERENCE.md section 4), offline."""

from __future__ import annotations

import json

import pytest

from cage.cli import main
from tests.conftest import CPU_PRESET, ROOT, TRANSPORT

# Official code at the paper configuration, measured.
PAPER_TRAINABLE = 115_339_530
PERCEIVER = 21_010_432
ATTN_UNET = 88_557_834
LORA_AND_PROJECTION = 2 * (2_359_296 + 524_800)
DINOV2_L_BASE = 304_368_640


def describe_json(capsys: pytest.CaptureFixture, *configs: str) -> dict:
    args = ["describe"]
    for config in configs:
        args += ["--config", config]
    assert main([*args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_paper_configuration_has_the_official_trainable_count(capsys: pytest.CaptureFixture) -> None:
    report = describe_json(capsys, TRANSPORT)
    components = report["components"]
    assert report["trainable"] == PAPER_TRAINABLE
    assert components["perceiver"] == {"trainable": PERCEIVER, "total": PERCEIVER}
    assert components["noise_predictor"] == {"trainable": ATTN_UNET, "total": ATTN_UNET}
    assert components["encoder"]["trainable"] == LORA_AND_PROJECTION
    # One frozen base shared by both cameras: counted once (the official code holds two copies).
    assert components["encoder"]["total"] == LORA_AND_PROJECTION + DINOV2_L_BASE
    assert (
        components["obs_time_embedding"]["trainable"] + components["camera_embedding"]["trainable"] == 3_072
    )
    assert report["total"] == PAPER_TRAINABLE + DINOV2_L_BASE


def test_describe_works_for_the_cpu_preset_and_prints_a_table(capsys: pytest.CaptureFixture) -> None:
    report = describe_json(capsys, TRANSPORT, CPU_PRESET)
    assert 0 < report["trainable"] < PAPER_TRAINABLE
    # Its DINOv2 has random weights (nothing to download): the base trains with the adapters, or
    # LoRA would only adapt meaningless features.
    encoder = report["components"]["encoder"]
    assert encoder["trainable"] == encoder["total"] > 0
    assert report["trainable"] == report["total"]
    assert main(["describe", "--config", TRANSPORT]) == 0
    table = capsys.readouterr().out
    assert "115,339,530" in table and "perceiver" in table


# ------------------------------------------------------------------------- every method and ablation config

EXPERIMENTS = ROOT / "experiments"
DP_ENCODER = 2 * 24_032_576  # ResNet-50 + GroupNorm + spatial softmax per camera (REFERENCE.md section 4)
DP_UNET = 92_355_466  # FiLM UNet on a 2048-d condition
FILM_UNET_4096 = DP_UNET + 2048 * 2 * (256 + 512 + 1024 + 1024 + 512 + 256) * 2  # 14,336 FiLM outputs
# config -> (trainable, {component: trainable}), offline at full size.
EXPECTED = {
    "methods/dp.yaml": (140_420_618, {"encoder": DP_ENCODER, "noise_predictor": DP_UNET}),
    "methods/rise_lite.yaml": (
        37_885_514,
        {"point_encoder": 1_494_592, "transformer": 16_815_104, "noise_predictor": 19_575_818},
    ),
    # T_o x 512 perceiver tokens = 2048: the same FiLM UNet as DP's.
    "ablations/no_attn_unet.yaml": (PAPER_TRAINABLE - ATTN_UNET + DP_UNET, {"noise_predictor": DP_UNET}),
    # 2 cameras x 4 steps x 512 averaged tokens = 4096; no perceiver left.
    "ablations/no_perceiver.yaml": (
        LORA_AND_PROJECTION + 3_072 + FILM_UNET_4096,
        {"noise_predictor": FILM_UNET_4096},
    ),
    "ablations/no_dinov2.yaml": (
        DP_ENCODER + 3_072 + FILM_UNET_4096,
        {"encoder": DP_ENCODER, "noise_predictor": FILM_UNET_4096},
    ),
    # One latent and one time embedding (512 + 512) fewer / four more.
    "ablations/obs_horizon_2.yaml": (PAPER_TRAINABLE - 2 * 1_024, {"perceiver": PERCEIVER - 2 * 512}),
    "ablations/obs_horizon_8.yaml": (PAPER_TRAINABLE + 4 * 1_024, {"perceiver": PERCEIVER + 4 * 512}),
    "ablations/geo_aug.yaml": (PAPER_TRAINABLE, {}),
}
PRESETS = {"methods/dp.yaml": "cpu_dp.yaml", "methods/rise_lite.yaml": "cpu_rise_lite.yaml"}


def test_every_method_and_ablation_config_has_an_expectation() -> None:
    configs = {
        str(p.relative_to(EXPERIMENTS))
        for d in ("methods", "ablations")
        for p in (EXPERIMENTS / d).glob("*.yaml")
    }
    assert configs == set(EXPECTED)


@pytest.mark.parametrize("config", sorted(EXPECTED))
def test_describe_each_config_offline(capsys: pytest.CaptureFixture, config: str) -> None:
    trainable, components = EXPECTED[config]
    report = describe_json(capsys, TRANSPORT, str(EXPERIMENTS / config))
    assert report["trainable"] == trainable
    for name, count in components.items():
        assert report["components"][name]["trainable"] == count, name
    # Its CPU preset composes after it and gives a smaller model of the same class.
    preset = EXPERIMENTS / "presets" / PRESETS.get(config, "cpu.yaml")
    small = describe_json(capsys, TRANSPORT, str(EXPERIMENTS / config), str(preset))
    assert 0 < small["trainable"] < trainable
    assert small["components"].keys() <= report["components"].keys()
