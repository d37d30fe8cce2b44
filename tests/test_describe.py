"""`cage describe`: parameter parity with the official CAGE code (REFERENCE.md section 4), offline."""

from __future__ import annotations

import json

import pytest

from cage.cli import main
from tests.conftest import CPU_PRESET, TRANSPORT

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
    main([*args, "--json"])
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
    assert 0 < report["trainable"] < report["total"] < PAPER_TRAINABLE
    main(["describe", "--config", TRANSPORT])
    table = capsys.readouterr().out
    assert "115,339,530" in table and "perceiver" in table
