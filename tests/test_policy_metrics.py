"""Validation metrics are torchmetrics means over samples: the same on two DDP ranks as on one process."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cage.data.actions import matrix_to_rot6d, rot6d_to_matrix
from cage.policies.metrics import ACTION_ERRORS, pose_errors
from tests.conftest import random_rotations

ROOT = Path(__file__).resolve().parents[1]

# Run as `python script.py DEVICES OUT SHARDS`; Lightning's DDP launcher starts rank 1 by running the script
# again. Sampling is replaced by the demonstrated chunk moved by a per-frame amount, so each sample's error
# is known and differs from its neighbours', and both runs see exactly the same values.
SCRIPT = """
import json, sys
import lightning as L
from cage import constants as K
from cage.data.datamodule import DemoDataModule
from cage.policies import CAGE

class OffsetCAGE(CAGE):
    def sample_actions(self, batch, num_inference_steps=None):
        actions = batch[K.ACTION].clone()
        actions[..., 0] += 0.02 * (1 + batch[K.FRAME_INDEX] % 5).float()[:, None]
        return actions

devices, out, shards = int(sys.argv[1]), sys.argv[2], sys.argv[3]
L.seed_everything(0)
policy = OffsetCAGE(image_size=28, resize_size=32, encoder="cnn", cnn_channels=(8, 8), token_dim=16,
                    perceiver_layers=1, perceiver_heads=2, unet_down_dims=(16, 32), unet_heads=2,
                    unet_step_embed_dim=16)
datamodule = DemoDataModule(shards, batch_size=4, num_workers=0, val_episodes=2, color_jitter=False)
trainer = L.Trainer(accelerator="cpu", devices=devices, strategy="ddp" if devices > 1 else "auto",
                    logger=False, enable_progress_bar=False, enable_model_summary=False)
(metrics,) = trainer.validate(policy, datamodule=datamodule)
if trainer.is_global_zero:
    json.dump(metrics, open(out, "w"))
"""


@pytest.mark.skipif(sys.platform != "linux", reason="gloo DDP test is run on Linux CI")
def test_validation_errors_are_the_same_on_two_ranks_as_on_one(
    synthetic_shards: Path, tmp_path: Path
) -> None:
    script = tmp_path / "validate.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    results = {}
    for devices in (1, 2):
        out = tmp_path / f"metrics-{devices}.json"
        run = subprocess.run(
            [sys.executable, str(script), str(devices), str(out), str(synthetic_shards)],
            capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr[-4000:]
        results[devices] = json.loads(out.read_text())
    # 2 held-out episodes of 12 frames: 24 windows, 3 whole batches of 4 per rank, nothing padded.
    for name in ACTION_ERRORS:
        one, two = results[1][f"val/{name}"], results[2][f"val/{name}"]
        assert two == pytest.approx(one, rel=1e-5), name
    assert results[1]["val/xyz_error_m"] > 0.005  # the offsets were measured, not zeros


def test_pose_errors_are_the_offsets_in_metres_and_degrees() -> None:
    generator = torch.Generator().manual_seed(0)
    rotations = matrix_to_rot6d(random_rotations(10, generator).float()).view(2, 5, 6)
    target = torch.cat([torch.rand(2, 5, 3, generator=generator), rotations, torch.full((2, 5, 1), 0.04)], -1)
    angle = math.radians(10.0)
    turn = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                         [0.0, 0.0, 1.0]])  # fmt: skip
    rotation = rot6d_to_matrix(target[..., 3:9]) @ turn  # 10 degrees about each pose's own z
    offset = torch.tensor([[0.03, 0.0, 0.04], [0.0, 0.0, 0.0]])  # 5 cm for the first sample, 0 for the second
    predicted = torch.cat(
        [target[..., :3] + offset[:, None], matrix_to_rot6d(rotation), target[..., 9:] + 0.01], -1
    )
    errors = pose_errors(predicted, target)
    assert set(errors) == set(ACTION_ERRORS) and all(e.shape == (2,) for e in errors.values())
    assert errors["xyz_error_m"].tolist() == pytest.approx([0.05, 0.0], abs=1e-6)
    assert errors["rotation_error_deg"].tolist() == pytest.approx([10.0, 10.0], abs=1e-3)
    assert errors["width_error_m"].tolist() == pytest.approx([0.01, 0.01], abs=1e-6)
