"""Shared fixtures: a tiny synthetic shard set written once per session, an isolated MLflow store."""

from __future__ import annotations

import os
from pathlib import Path

# On a shared CPU, OpenMP threads that spin while a sibling thread is descheduled make small ops 5-10x
# slower (the suite took 3x longer on 2 busy cores); passive waiting costs nothing here. Set before torch
# loads its OpenMP runtime.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TRANSPORT = str(ROOT / "experiments" / "transport.yaml")
CPU_PRESET = str(ROOT / "experiments" / "presets" / "cpu.yaml")
TINY = str(ROOT / "tests" / "configs" / "tiny_cage.yaml")

torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture(scope="session", autouse=True)
def isolated_mlflow(tmp_path_factory: pytest.TempPathFactory):
    """Every MLflow write of the test session goes to a temporary sqlite store, artifacts included: a
    sqlite store keeps them in ``./mlruns`` of the working directory, so the session runs in the store's
    folder (the tests name every file they read by its absolute path)."""
    root = tmp_path_factory.mktemp("mlflow")
    old, cwd = os.environ.get("MLFLOW_TRACKING_URI"), os.getcwd()
    os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{root / 'mlflow.db'}"
    os.chdir(root)
    try:
        yield os.environ["MLFLOW_TRACKING_URI"]
    finally:
        os.chdir(cwd)
        if old is None:
            os.environ.pop("MLFLOW_TRACKING_URI", None)
        else:
            os.environ["MLFLOW_TRACKING_URI"] = old


@pytest.fixture(scope="session")
def synthetic_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An odd number of short synthetic episodes (so rank splits are uneven)."""
    from cage.data.sources.synthetic import write_synthetic

    out = tmp_path_factory.mktemp("shards") / "synthetic"
    write_synthetic(str(out), episodes=5, frames=12, image_size=32, seed=0)
    return out


def assert_same_bounds(actual: dict, expected: dict) -> None:
    """Action-codec bounds (as from `ActionCodec.bounds()`) agree to float32 precision."""
    assert actual["representation"] == expected["representation"]
    for key in ("workspace_low", "workspace_high", "width_max", "reach"):
        assert actual[key] == pytest.approx(expected[key], abs=1e-6), key


def random_rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) rotations from random unit quaternions (uniform over SO(3))."""
    w, x, y, z = torch.nn.functional.normalize(torch.randn(n, 4, generator=generator, dtype=torch.float64)).T
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(row, -1) for row in rows], -2)
