"""`cage data generate`: expert demonstrations from the simulator, written as shards that load back;
`cage data positions`: their initial layouts as evaluation positions."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from cage.cli import main
from cage.constants import ACTION, EPISODE_INDEX, FRAME_INDEX
from cage.data.datamodule import DemoDataModule, split_episodes
from cage.data.manifest import MANIFEST_NAME
from cage.data.shards import iter_episodes, resolve_shards
from cage.data.sources.sim import generate, generated_source, outdated
from cage.data.spec import DataSpec
from cage.data.windows import chunk_reach
from cage.evaluation.positions import demo_positions, load_positions
from cage.sim.experts import transport as transport_expert
from cage.sim.experts.transport import TransportExpert
from tests.conftest import TINY, TRANSPORT

SIZE = 32


@pytest.fixture(scope="module")
def sim_shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "transport"
    args = ["data", "generate", "--task", "transport", "--episodes", "2", "--out", str(out)]
    assert main([*args, "--image_size", str(SIZE), "--seed", "5"]) == 0
    return out


def test_generated_shards_load_with_depth_and_calibration(sim_shards: Path) -> None:
    shard_set = resolve_shards(sim_shards)
    layout = shard_set.manifest["cameras"]
    assert set(layout) == {"fixed", "in_hand"} and shard_set.manifest["fps"] == 10.0
    assert layout["fixed"]["depth"] and layout["fixed"]["intrinsics"] and layout["fixed"]["extrinsics"]
    episodes = [episode for _, episode in iter_episodes(shard_set)]
    assert len(episodes) == 2
    for episode in episodes:
        frames = episode.num_frames
        assert 40 < frames <= 150
        assert episode.frames["fixed"].shape == episode.frames["in_hand"].shape == (frames, SIZE, SIZE, 3)
        assert (
            episode.depth["fixed"].shape == (frames, SIZE, SIZE) and episode.depth["fixed"].dtype == np.uint16
        )
        assert episode.intrinsics["fixed"].shape == (3, 3) and episode.extrinsics["fixed"].shape == (4, 4)
        np.testing.assert_allclose(np.diff(episode.timestamps), 0.1)
        assert episode.metadata["task"] == "transport" and episode.metadata["success"] is True
        assert episode.metadata["stages"] == {"reach": True, "grasp": True, "drop": True}
        # Commanded targets lead the measured TCP by a little, never by much.
        gap = np.linalg.norm(episode.action[:, :3] - episode.proprio[:, :3], axis=1)
        assert 0.0 < gap.max() < 0.06
        assert episode.action[:, 9].min() < 0.02 < episode.action[:, 9].max(), "the gripper closes and opens"
    assert [e.metadata["seed"] for e in episodes] == [5, 6]


def test_relative_training_targets_fill_the_clip_range_on_every_axis_and_never_leave_it(
    sim_shards: Path,
) -> None:
    # The demo's data, every served chunk: DDIM clips its clean-sample estimates to [-1, 1], so a target
    # outside is never produced, and a range the targets leave unused is resolution lost.
    spec = DataSpec(("fixed", "in_hand"), obs_horizon=2, action_horizon=20, image_size=28, resize_size=32)
    datamodule = DemoDataModule(str(sim_shards), batch_size=64, num_workers=0, val_episodes=0, spec=spec)
    datamodule.setup("fit")
    codec = datamodule.action_codec
    reaches = [chunk_reach(e.proprio, e.action, 20) for _, e in iter_episodes(resolve_shards(sim_shards))]
    assert codec.reach.tolist() == pytest.approx(np.max(reaches, axis=0).tolist())
    targets, served = [], set()
    for batch in datamodule.train_dataloader():
        served |= set(zip(batch[EPISODE_INDEX].tolist(), batch[FRAME_INDEX].tolist(), strict=True))
        targets.append(batch[ACTION][..., :3])
    targets = torch.cat(targets)
    assert len(served) == sum(e["num_frames"] for e in resolve_shards(sim_shards).episodes)
    assert torch.allclose(targets.abs().amax(dim=(0, 1)), torch.ones(3), atol=1e-5)  # each axis: max 1


def test_parallel_workers_write_the_same_episodes(sim_shards: Path, tmp_path: Path) -> None:
    manifest = generate(
        "transport", episodes=2, out=str(tmp_path / "parallel"), workers=2, image_size=SIZE, seed=5
    )
    assert resolve_shards(Path(manifest).parent).manifest["source"] == {
        "generator": "cage.sim", "task": "transport", "expert": "TransportExpert",
        "expert_revision": TransportExpert.revision, "image_size": SIZE, "first_seed": 5,
    }  # fmt: skip
    serial = [e for _, e in iter_episodes(resolve_shards(sim_shards))]
    parallel = [e for _, e in iter_episodes(resolve_shards(Path(manifest).parent))]
    for a, b in zip(serial, parallel, strict=True):
        assert a.metadata == b.metadata
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.proprio, b.proprio)


def test_a_fit_on_demonstrations_an_older_expert_wrote_warns_and_names_the_field(
    sim_shards: Path, tmp_path: Path
) -> None:
    def fit(shards: Path) -> list[str]:
        args = ["fit", "--config", TRANSPORT, "--config", TINY, "--data.shards", str(shards)]
        args += ["--trainer.fast_dev_run", "true", "--trainer.default_root_dir", str(tmp_path)]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert main(args) == 0
        return [str(w.message) for w in caught if "'source." in str(w.message)]

    assert fit(sim_shards) == []
    older = tmp_path / "older"
    shutil.copytree(sim_shards, older)
    manifest = json.loads((older / MANIFEST_NAME).read_text())
    manifest["source"]["expert_revision"] = TransportExpert.revision - 1
    (older / MANIFEST_NAME).write_text(json.dumps(manifest))
    (message,) = fit(older)
    assert message.startswith(f"{older / MANIFEST_NAME}: field 'source.expert_revision' is ")
    assert f"TransportExpert revision {TransportExpert.revision}" in message


def test_outdated_names_the_field_that_differs_from_this_cages_expert() -> None:
    current = generated_source("transport", image_size=SIZE, seed=5)
    assert outdated(current) is None and outdated(current, "transport") is None
    other_task = outdated(current, "dumping")
    assert other_task.startswith("field 'source.task' is 'transport', but this cage's dumping")
    unknown = outdated({**current, "task": "stacking"})
    assert unknown.startswith("field 'source.task' is 'stacking', none of this cage's tasks (")
    assert outdated(None, "transport").startswith("no field 'source'")
    assert outdated(None).startswith("field 'source.task' is None, none of")


def test_failed_expert_episodes_are_not_kept(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(transport_expert, "DROP_REGION", (0.45, 0.6, 0.12, 0.2))  # drops in the left half
    with pytest.raises(RuntimeError, match="only 0 of 3 expert episodes succeeded"):
        generate("transport", episodes=1, out=str(tmp_path / "none"), image_size=SIZE)
    assert not (tmp_path / "none").exists(), "nothing half-written is left behind"


def test_demo_positions_are_the_recorded_starts_split_like_the_data_module(
    sim_shards: Path, tmp_path: Path
) -> None:
    """`cage data positions`: a positions file of the demonstrations' initial layouts, per split."""
    starts = {e.metadata["seed"]: e.metadata["init"] for _, e in iter_episodes(resolve_shards(sim_shards))}
    documents = {}
    for split in ("train", "val", "all"):
        out = tmp_path / split / "positions.json"
        args = ["data", "positions", "--shards", str(sim_shards), "--split", split, "--out", str(out)]
        assert main(args) == 0
        documents[split] = load_positions(out)
    train, val = split_episodes([0, 1], 0.1, 42)  # the data module's default split of 2 episodes
    assert documents["train"]["source"]["episodes"] == train and documents["val"]["source"]["episodes"] == val
    assert documents["all"]["n"] == 2 and documents["all"]["task"] == "transport"
    recorded = [starts[seed] for seed in (5, 6)]  # episodes 0 and 1 are seeds 5 and 6
    for got, want in zip(documents["all"]["positions"], recorded, strict=True):
        for name, pose in want["objects"].items():
            np.testing.assert_allclose(got["objects"][name]["xy"], pose["xy"])
            assert got["objects"][name]["yaw"] == pytest.approx(pose["yaw"])
    assert documents["train"]["positions"] + documents["val"]["positions"] == [
        documents["all"]["positions"][i] for i in train + val
    ]


def test_demo_positions_do_not_replace_a_positions_file_unless_asked(
    sim_shards: Path, tmp_path: Path, capsys
) -> None:
    """Evaluations may have started their trials from the file: `cage evaluate robot positions`' rule."""
    out = tmp_path / "starts.json"
    args = ["data", "positions", "--shards", str(sim_shards), "--split", "all", "--n", "1", "--out", str(out)]
    assert main(args) == 0
    written = out.read_bytes()
    capsys.readouterr()
    assert main([*args[:-4], "--n", "2", "--out", str(out)]) == 2
    assert (
        "already holds evaluation positions (starts.json); pass --overwrite true" in capsys.readouterr().err
    )
    assert out.read_bytes() == written
    with pytest.raises(FileExistsError):  # before the shards are read: these do not exist
        demo_positions(str(tmp_path / "missing"), str(out))
    assert main([*args[:-4], "--n", "2", "--out", str(out), "--overwrite", "true"]) == 0
    assert load_positions(out)["n"] == 2


def test_demo_positions_of_shards_without_starts_is_one_clear_error(
    synthetic_shards: Path, tmp_path: Path
) -> None:
    out = tmp_path / "positions.json"
    with pytest.raises(ValueError, match=r"ep\d+.*'metadata.init' is missing"):
        demo_positions(str(synthetic_shards), str(out), split="all")
    assert not out.exists()
