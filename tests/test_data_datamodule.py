"""Windows, augmentation and DemoDataModule: ranks, workers, epochs, validation split, errors."""

import collections
import colorsys
import json
import random
import shutil
import tarfile
from types import SimpleNamespace

import lightning as L
import numpy as np
import pytest
import torch

from cage.constants import (
    ACTION,
    ACTION_IS_PAD,
    AUGMENT_SEED,
    DEPTH,
    EPISODE_INDEX,
    EXTRINSICS,
    FRAME_INDEX,
    IMAGES,
    INTRINSICS,
    PROPRIO,
    REFERENCE_POSE,
)
from cage.data import shard_reader
from cage.data.actions import pose10_to_matrix
from cage.data.augment import Augmenter, center_crop, eval_transform, preprocess_frames
from cage.data.datamodule import DemoDataModule, split_episodes
from cage.data.episode import Episode
from cage.data.manifest import verify_shards
from cage.data.shards import ShardError, iter_episodes, resolve_shards, write_shards
from cage.data.sources.synthetic import synthetic_episodes
from cage.data.spec import DataSpec
from cage.data.stream import EpochDataLoader
from cage.data.windows import moving_frames, plan_rank, split_for_worker, take_frames, window_indices

NUM_EPISODES, NUM_FRAMES = 6, 8
SPEC = DataSpec(
    cameras=("fixed", "in_hand"),
    obs_horizon=2,
    action_horizon=3,
    image_size=24,
    resize_size=28,
    depth_cameras=("fixed",),
)


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("dm") / "set"
    episodes = synthetic_episodes(NUM_EPISODES, frames_per_episode=NUM_FRAMES, image_size=32, seed=3)
    write_shards(episodes, out, episodes_per_shard=2, progress=False)
    return out


@pytest.fixture(scope="module")
def raw_episodes(shard_dir):
    """The episodes as stored (after JPEG), by index."""
    return {entry["index"]: episode for entry, episode in iter_episodes(resolve_shards(shard_dir))}


def make_datamodule(shards, rank=0, world_size=1, epoch=0, device="cpu", **kwargs):
    kwargs = {"batch_size": 4, "num_workers": 0, "val_episodes": 1, "spec": SPEC, **kwargs}
    datamodule = DemoDataModule(str(shards), **kwargs)
    # Stands in for the Trainer attributes the data module reads (rank, world size, epoch, device).
    datamodule.trainer = SimpleNamespace(
        global_rank=rank,
        world_size=world_size,
        current_epoch=epoch,
        strategy=SimpleNamespace(root_device=torch.device(device)),
    )
    datamodule.setup("fit")
    return datamodule


def windows_of(loader):
    """(episode, frame) of every sample, batch by batch."""
    return [list(zip(b[EPISODE_INDEX].tolist(), b[FRAME_INDEX].tolist(), strict=True)) for b in loader]


def test_window_indices_clip_and_pad():
    obs, action, is_pad = window_indices(num_frames=5, t=0, obs_horizon=3, action_horizon=2)
    assert obs.tolist() == [0, 0, 0] and action.tolist() == [0, 1] and not is_pad.any()
    obs, action, is_pad = window_indices(num_frames=5, t=3, obs_horizon=3, action_horizon=4)
    assert obs.tolist() == [1, 2, 3] and action.tolist() == [3, 4, 4, 4]
    assert is_pad.tolist() == [False, False, True, True]


@pytest.mark.parametrize("world_size", [1, 2, 3, 4])
def test_plan_serves_every_window_with_equal_whole_batches(world_size):
    rng = random.Random(world_size)
    for _ in range(20):
        lengths = [(episode, rng.randint(1, 9)) for episode in rng.sample(range(50), rng.randint(1, 6))]
        batch_size, num_workers = rng.randint(1, 5), rng.randint(1, 3)
        everything = {(e, t) for e, n in lengths for t in range(n)}
        per_rank = [plan_rank(lengths, rank, world_size, batch_size) for rank in range(world_size)]
        assert len({len(p) for p in per_rank}) == 1 and len(per_rank[0]) % batch_size == 0
        assert len(per_rank[0]) == -(-len(everything) // (world_size * batch_size)) * batch_size
        served = [w for p in per_rank for w in p]
        assert set(served) == everything
        assert (
            len(served) - len(everything) < world_size * batch_size + world_size
        )  # duplicates: padding only
        for windows in per_rank:
            parts = [split_for_worker(windows, batch_size, w, num_workers) for w in range(num_workers)]
            assert [w for part in parts for w in part] == windows
            assert all(len(part) % batch_size == 0 for part in parts)


def test_two_ranks_two_workers_cover_each_window_once_per_epoch(shard_dir):
    orders = []
    for epoch in (0, 1):
        per_rank = []
        for rank in (0, 1):
            datamodule = make_datamodule(shard_dir, rank, 2, epoch, num_workers=2, batch_size=3)
            loader = datamodule.train_dataloader()
            batches = windows_of(loader)
            assert len(batches) == len(loader) == 7 and all(len(b) == 3 for b in batches)
            per_rank.append([w for b in batches for w in b])
        train, val = set(datamodule.train_set.episodes), set(datamodule.val_set.episodes)
        assert len(val) == 1 and not train & val
        everything = {(e, t) for e in train for t in range(NUM_FRAMES)}  # 40 windows
        served = per_rank[0] + per_rank[1]  # ceil(40 / (2 * 3)) * 3 = 21 per rank
        assert set(served) == everything
        assert sum((collections.Counter(served) - collections.Counter(everything)).values()) == 2
        assert not set(per_rank[0]) & set(per_rank[1])  # each rank pads with its own windows
        orders.append(served)
    assert orders[0] != orders[1]


def test_each_episode_decoded_once_per_pass(shard_dir, monkeypatch):
    decoded: list[tuple[str, int]] = []  # (episode key, frames decoded)
    decode = shard_reader.decode_record

    def spy(record, shard_set, entry, cameras=None, depth_cameras=None):
        episode = decode(record, shard_set, entry, cameras, depth_cameras)
        decoded.append((entry["key"], episode.num_frames * len(episode.frames)))
        return episode

    monkeypatch.setattr(shard_reader, "decode_record", spy)
    datamodule = make_datamodule(shard_dir, val_episodes=2)
    for dataset, loader in ((datamodule.train_set, datamodule.train_dataloader()),
                            (datamodule.val_set, datamodule.val_dataloader())):  # fmt: skip
        decoded.clear()
        assert sum(len(b) for b in windows_of(loader)) >= len(dataset.episodes) * NUM_FRAMES
        assert len(decoded) == len({key for key, _ in decoded}) == len(dataset.episodes)
        assert sum(frames for _, frames in decoded) == len(dataset.episodes) * NUM_FRAMES * len(SPEC.cameras)


def _assert_same_batches(batches, expected):
    assert len(batches) == len(expected)
    for batch, reference in zip(batches, expected, strict=True):
        assert batch.keys() == reference.keys()
        for key, value in reference.items():
            if isinstance(value, dict):
                assert all(torch.equal(batch[key][c], x) for c, x in value.items()), key
            else:
                assert torch.equal(batch[key], value), key


def test_cached_episodes_serve_the_same_batches_without_reading_again(shard_dir, tmp_path):
    shutil.copytree(shard_dir, tmp_path / "set")
    options = dict(val_episodes=1, filter_frames=True, geometric_augmentation=True, batch_size=3)
    for rank, world_size in ((1, 2), (0, 1)):  # the last deletes the shards once read
        streamed = make_datamodule(shard_dir, rank, world_size, **options)
        cached = make_datamodule(tmp_path / "set", rank, world_size, cache_decoded=True, **options)
        for epoch in range(3):
            streamed.trainer.current_epoch = cached.trainer.current_epoch = epoch
            expected = list(streamed.train_dataloader())
            _assert_same_batches(list(cached.train_dataloader()), expected)
            _assert_same_batches(list(cached.val_dataloader()), list(streamed.val_dataloader()))
            if world_size == 1 and epoch == 0:  # every shard has been read: the files are not needed again
                for shard in (tmp_path / "set").glob("*.tar"):
                    shard.unlink()
    with pytest.raises(ValueError, match="cache_decoded needs num_workers=0"):
        DemoDataModule(str(shard_dir), num_workers=2, cache_decoded=True)


def test_batches_follow_the_contract_and_decode_back_to_the_episode(shard_dir, raw_episodes):
    datamodule = make_datamodule(shard_dir, val_episodes=2)
    codec = datamodule.action_codec
    batches = list(datamodule.val_dataloader())
    batch = batches[0]
    assert set(batch[IMAGES]) == {"fixed", "in_hand"} and set(batch[DEPTH]) == {"fixed"}
    assert batch[IMAGES]["fixed"].shape == (4, 2, 3, 24, 24) and batch[IMAGES]["fixed"].dtype == torch.uint8
    assert batch[PROPRIO].shape == (4, 2, 10) and batch[ACTION].shape == (4, 3, 10)
    assert batch[DEPTH]["fixed"].shape == (4, 2, 32, 32) and batch[DEPTH]["fixed"].dtype == torch.float32
    assert batch[INTRINSICS]["fixed"].shape == (4, 3, 3) and batch[EXTRINSICS]["fixed"].shape == (4, 4, 4)
    for batch in batches:
        for i, (episode, t) in enumerate(
            zip(batch[EPISODE_INDEX].tolist(), batch[FRAME_INDEX].tolist(), strict=True)
        ):
            raw = raw_episodes[episode]
            obs, action, is_pad = window_indices(NUM_FRAMES, t, SPEC.obs_horizon, SPEC.action_horizon)
            reference = torch.from_numpy(raw.proprio[t])
            assert torch.allclose(batch[REFERENCE_POSE][i], pose10_to_matrix(reference)[0])
            decoded = codec.decode(batch[ACTION][i], batch[REFERENCE_POSE][i])
            assert torch.allclose(decoded, torch.from_numpy(raw.action[action]), atol=1e-5)
            assert torch.allclose(
                codec.decode(batch[PROPRIO][i], batch[REFERENCE_POSE][i])[-1], reference, atol=1e-5
            )
            assert batch[ACTION_IS_PAD][i].tolist() == is_pad.tolist()
            # Validation sees the inference transform: no augmentation.
            expected = eval_transform(raw.frames["in_hand"][obs], SPEC.image_size, SPEC.resize_size)
            assert torch.equal(batch[IMAGES]["in_hand"][i], expected)
            depth = torch.from_numpy(raw.depth["fixed"][obs].astype(np.float32) / 1000.0)
            assert torch.equal(batch[DEPTH]["fixed"][i], depth)


def test_validation_is_held_out_by_episode_and_deterministic():
    episodes = list(range(10))
    train, val = split_episodes(episodes, 0.2, seed=42)
    assert len(val) == 2 and sorted(train + val) == episodes
    assert split_episodes(episodes, 0.2, seed=42) == (train, val)
    assert len(split_episodes(episodes, 3, seed=0)[1]) == 3
    assert len(split_episodes([4, 9], 0.1, seed=0)[1]) == 1  # at least one with >= 2 episodes
    assert split_episodes([4], 0.1, seed=0) == ([4], [])
    assert split_episodes(episodes, 0, seed=0) == (episodes, [])
    with pytest.raises(ValueError, match="val_episodes"):
        split_episodes(episodes, 10, seed=0)


def test_no_validation_when_disabled(shard_dir):
    datamodule = make_datamodule(shard_dir, val_episodes=0)
    assert datamodule.val_dataloader() == [] and len(datamodule.train_set.episodes) == NUM_EPISODES


def test_color_jitter_is_one_draw_shared_by_cameras_and_frames():
    frame = torch.randint(
        0, 256, (1, 3, 28, 28), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    images = {"fixed": frame.repeat(3, 1, 1, 1), "in_hand": frame.repeat(3, 1, 1, 1)}  # (T_o, 3, R, R)
    augment = Augmenter(24, color_jitter=True, jitter_p=1.0)
    out = augment(images, seed=5)
    reference = out["fixed"][0]
    assert not torch.equal(reference, center_crop(frame[0], 24))  # the jitter was applied
    assert all(torch.equal(x, reference) for camera in out.values() for x in camera)
    assert torch.equal(augment(images, seed=5)["in_hand"], out["in_hand"])  # seeded
    assert not torch.equal(augment(images, seed=6)["fixed"], out["fixed"])


def test_hue_jitter_zero_keeps_every_pixels_hue():
    """hue=0 (the CPU preset) drops the hue shift only: brightness, contrast and saturation still apply."""

    def hue(image: torch.Tensor) -> float:  # HSV hue of a uniform image, in [0, 1)
        return colorsys.rgb_to_hsv(*(image[:, 0, 0].float() / 255).tolist())[0]

    images = {"fixed": torch.tensor([200, 90, 50], dtype=torch.uint8).view(1, 3, 1, 1).expand(2, 3, 28, 28)}
    before = hue(images["fixed"][0])
    for hue_range, shifted in ((0.0, False), (0.1, True)):
        outs = [Augmenter(24, hue=hue_range, jitter_p=1.0)(images, seed=seed)["fixed"] for seed in range(8)]
        assert any(not torch.equal(out, center_crop(images["fixed"], 24)) for out in outs)
        # uint8 rounding moves the hue of a mid colour by < 0.005; a 0.1 hue draw moves it by up to 0.1
        moved = [min(abs(hue(out[0]) - before), 1 - abs(hue(out[0]) - before)) for out in outs]
        assert (max(moved) > 0.02) is shifted, (hue_range, moved)


def test_geometric_augmentation_shared_across_frames_of_one_camera():
    frame = torch.randint(
        0, 256, (1, 3, 28, 28), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    images = {"fixed": frame.repeat(2, 1, 1, 1), "in_hand": frame.repeat(2, 1, 1, 1)}
    augment = Augmenter(24, color_jitter=False, geometric_cameras=("fixed",))
    state = torch.get_rng_state()
    outs = [augment(images, seed=seed) for seed in range(4)]
    assert torch.equal(torch.get_rng_state(), state)  # the caller's RNG is left alone
    for out in outs:
        assert out["fixed"].shape == (2, 3, 24, 24) and torch.equal(out["fixed"][0], out["fixed"][1])
        assert torch.equal(out["in_hand"], center_crop(images["in_hand"], 24))
    assert any(not torch.equal(out["fixed"][0], center_crop(frame[0], 24)) for out in outs)


def test_windows_copy_frames_in_their_own_memory_layout():
    """The batches stay bit for bit what they were, layout included: training's arithmetic depends on it."""
    frames = torch.randint(
        0, 256, (6, 40, 40, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(2)
    )
    resized = preprocess_frames(frames.numpy(), 28)  # channels-last memory, as the resize returns it
    for rows in (torch.tensor([4, 1, 1]), torch.tensor([0, 0, 1]), torch.tensor([2, 3, 4])):
        for x in (resized, resized.contiguous()):
            taken = take_frames(x, rows)
            assert torch.equal(taken, x[rows]) and taken.stride() == x[rows].stride()
        assert not resized.is_contiguous() and take_frames(resized, rows).is_contiguous(
            memory_format=torch.channels_last
        )
    # Consecutive rows (a window past the episode's start) are served without a copy; others are copied.
    assert take_frames(resized, torch.tensor([2, 3, 4])).data_ptr() == resized[2].data_ptr()
    assert take_frames(resized, torch.tensor([0, 0, 1])).untyped_storage().data_ptr() != (
        resized.untyped_storage().data_ptr()
    )


def test_preprocess_accepts_numpy_and_tensors():
    frames = np.random.default_rng(0).integers(0, 256, (2, 30, 40, 3), dtype=np.uint8)
    frames.flags.writeable = False
    out = preprocess_frames(frames, 20)
    assert out.shape == (2, 3, 20, 20) and out.dtype == torch.uint8
    assert torch.equal(out, preprocess_frames(torch.from_numpy(frames.copy()), 20))
    assert eval_transform(frames, 16, 20).shape == (2, 3, 16, 16)


def test_bounds_from_manifest_with_margin_or_given(shard_dir):
    datamodule = make_datamodule(shard_dir)
    stats = datamodule.manifest["stats"]
    bounds = datamodule.action_codec.bounds()
    expected_low = np.minimum(stats["proprio"]["min"][:3], stats["action"]["min"][:3]) - 0.05
    np.testing.assert_allclose(bounds["workspace_low"], expected_low, atol=1e-6)
    assert bounds["width_max"] == pytest.approx(max(stats["proprio"]["max"][9], stats["action"]["max"][9]))
    given = make_datamodule(shard_dir, workspace_low=[0, -1, 0], workspace_high=[1, 1, 0.5], width_max=0.1)
    assert given.action_codec.bounds()["workspace_high"] == [1.0, 1.0, 0.5]
    with pytest.raises(ValueError, match="workspace_low and workspace_high"):
        DemoDataModule(str(shard_dir), workspace_low=[0, 0, 0])


def test_spec_the_data_cannot_serve_is_named(shard_dir):
    for spec, camera in (
        (DataSpec(cameras=("fixed", "wrist"), obs_horizon=1, action_horizon=1), "wrist"),
        (
            DataSpec(cameras=("fixed",), obs_horizon=1, action_horizon=1, depth_cameras=("in_hand",)),
            "in_hand",
        ),
    ):
        with pytest.raises(ShardError, match=rf"manifest\.json: .*camera '{camera}'"):
            make_datamodule(shard_dir, spec=spec)
    with pytest.raises(ValueError, match="needs a DataSpec"):
        DemoDataModule(str(shard_dir)).setup("fit")


def test_errors_in_workers_surface_clearly(shard_dir, tmp_path):
    broken = shutil.copytree(shard_dir, tmp_path / "set")
    manifest = json.loads((broken / "manifest.json").read_text())
    manifest["cameras"]["fixed"]["height"] = 30
    (broken / "manifest.json").write_text(json.dumps(manifest))
    loader = make_datamodule(broken, num_workers=2).train_dataloader()
    with pytest.raises(
        ShardError, match=r"shard-00000\d\.tar \[ep00000\d\]: 'rgb\.fixed\.000000\.jpg' is 32x32"
    ):
        list(loader)


def test_truncated_shard_fails_in_setup(shard_dir, tmp_path):
    broken = shutil.copytree(shard_dir, tmp_path / "set")
    shard = broken / "shard-000001.tar"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    with pytest.raises(ShardError, match=r"shard-000001\.tar: .*truncated"):
        make_datamodule(broken)


def test_epoch_loader_needs_fresh_workers(shard_dir):
    with pytest.raises(ValueError, match="non-persistent"):
        EpochDataLoader(make_datamodule(shard_dir).train_set, num_workers=1, persistent_workers=True)


class _RecordingModule(L.LightningModule):
    """The smallest policy: declares its DataSpec and records which windows it was fed."""

    data_spec = SPEC

    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(10, 10)
        self.seen = collections.defaultdict(list)

    def training_step(self, batch, batch_idx):
        windows = zip(batch[EPISODE_INDEX].tolist(), batch[FRAME_INDEX].tolist(), strict=True)
        self.seen[("train", self.current_epoch)].extend(windows)
        self.seen["train keys"].extend(batch)
        self.seen["train image sides"].extend(x.shape[-1] for x in batch[IMAGES].values())
        return torch.nn.functional.mse_loss(self.layer(batch[PROPRIO]), batch[PROPRIO])

    def validation_step(self, batch, batch_idx):
        self.seen[("val", self.current_epoch)].extend(batch[EPISODE_INDEX].tolist())

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def fit_recording(shard_dir, trainer_args: dict, **data_args) -> tuple[_RecordingModule, DemoDataModule]:
    """Fit `_RecordingModule` on the shards with a quiet CPU Trainer; returns it and its data module."""
    module = _RecordingModule()
    datamodule = DemoDataModule(str(shard_dir), batch_size=8, num_workers=0, val_episodes=1, **data_args)
    quiet = dict(
        logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False
    )
    trainer = L.Trainer(accelerator="cpu", num_sanity_val_steps=0, **quiet, **trainer_args)
    trainer.fit(module, datamodule=datamodule)
    return module, datamodule


# Lightning warns that an IterableDataset's length may be wrong with several workers; ours is exact.
@pytest.mark.filterwarnings("ignore:Your `IterableDataset` has `__len__` defined")
def test_fit_takes_spec_from_the_policy_and_epochs_from_the_trainer(shard_dir):
    module, datamodule = fit_recording(shard_dir, dict(max_epochs=2))
    train, val = set(datamodule.train_set.episodes), set(datamodule.val_set.episodes)
    everything = {(e, t) for e in train for t in range(NUM_FRAMES)}
    for epoch in (0, 1):
        assert sorted(module.seen[("train", epoch)]) == sorted(everything)
        assert set(module.seen[("val", epoch)]) == val
    assert module.seen[("train", 0)] != module.seen[("train", 1)]
    assert datamodule.train_set.augment_in_loader  # "auto" on a CPU trainer: in the loader workers
    assert set(module.seen["train image sides"]) == {SPEC.image_size}


def test_augmentation_after_the_transfer_gives_the_loaders_batches(shard_dir):
    options = dict(val_episodes=0, geometric_augmentation=True, color_jitter=True)
    in_loader = make_datamodule(shard_dir, augment_on="loader", **options)
    on_device = make_datamodule(shard_dir, augment_on="device", **options)
    pairs = list(zip(in_loader.train_dataloader(), on_device.train_dataloader(), strict=True))
    for expected, batch in pairs:
        assert {x.shape[-1] for x in batch[IMAGES].values()} == {SPEC.resize_size}  # the workers only decode
        assert len(batch[AUGMENT_SEED]) == len(batch[ACTION])
        batch = on_device.on_after_batch_transfer(batch, dataloader_idx=0)
        assert AUGMENT_SEED not in batch and batch.keys() == expected.keys()
        for camera, images in expected[IMAGES].items():
            assert torch.equal(batch[IMAGES][camera], images), camera
        assert torch.equal(batch[ACTION], expected[ACTION])
    plain = make_datamodule(shard_dir, val_episodes=0, color_jitter=False).train_dataloader()
    assert not all(  # there was augmentation to move
        torch.equal(p[IMAGES]["fixed"], e[IMAGES]["fixed"]) for p, (e, _) in zip(plain, pairs, strict=True)
    )
    with pytest.raises(ValueError, match="one seed per sample: 1 seeds"):
        on_device.train_set.augmenter.augment_batch(pairs[0][0][IMAGES], [0])
    # The colour jitter's probability (RISE-lite's 0.2): never jittered at 0, jittered alike at 1.
    never = make_datamodule(shard_dir, val_episodes=0, color_jitter=True, color_jitter_p=0.0)
    for p, n in zip(plain, never.train_dataloader(), strict=True):
        assert torch.equal(p[IMAGES]["fixed"], n[IMAGES]["fixed"])
    assert make_datamodule(shard_dir, color_jitter_p=0.2).train_set.augmenter.color.p == 0.2
    with pytest.raises(ValueError, match="color_jitter_p is a probability"):
        DemoDataModule(str(shard_dir), color_jitter_p=1.5)
    # "auto" hands the augmentation to the device when the Trainer trains on a GPU (its root device).
    assert not make_datamodule(shard_dir, device="cuda:0", augment_on="auto").train_set.augment_in_loader
    assert make_datamodule(shard_dir, device="cuda:0", augment_on="loader").train_set.augment_in_loader


@pytest.mark.filterwarnings("ignore:Your `IterableDataset` has `__len__` defined")
def test_a_fit_augmenting_on_the_device_trains_on_cropped_images(shard_dir):
    module, _ = fit_recording(shard_dir, dict(max_steps=2), augment_on="device")
    assert set(module.seen["train image sides"]) == {SPEC.image_size}
    assert AUGMENT_SEED not in module.seen["train keys"]
    with pytest.raises(ValueError, match="augment_on must be"):
        DemoDataModule(str(shard_dir), augment_on="gpu")


def _pose(x=0.0, yaw=0.0, width=0.08):
    """A (10,) pose at (0.5 + x, 0, 0.2), turned by yaw about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([0.5 + x, 0.0, 0.2, c, -s, 0.0, s, c, 0.0, width], dtype=np.float32)


def test_moving_frames_keeps_what_moved_since_the_last_kept_frame():
    step = np.pi / 24
    proprio = np.stack([
        _pose(),                                     # 0 kept: the first frame
        _pose(x=0.003),                              # 1 3 mm: dropped
        _pose(x=0.006),                              # 2 6 mm from frame 0 (small steps add up): kept
        _pose(x=0.006),                              # 3 a still hold: dropped
        _pose(x=0.006, yaw=step + 0.01),             # 4 turned more than pi / 24: kept
        _pose(x=0.006, yaw=step + 0.01, width=0.084),  # 5 width 4 mm: dropped
        _pose(x=0.006, yaw=step + 0.01, width=0.086),  # 6 width 6 mm: kept
        _pose(x=0.006, yaw=2 * step, width=0.086),   # 7 turned less than pi / 24: dropped
    ])  # fmt: skip
    assert moving_frames(proprio, 0.005, step, 0.005).tolist() == [0, 2, 4, 6]
    assert moving_frames(proprio, 0.0, 0.0, 0.0).tolist() == [0, 1, 2, 4, 5, 6, 7]  # holds only
    assert moving_frames(proprio[:1], 0.005, step, 0.005).tolist() == [0]


def test_frame_filter_serves_windows_over_the_kept_frames(tmp_path):
    episodes = list(synthetic_episodes(4, frames_per_episode=10, image_size=32, seed=5))
    for episode in episodes:  # the gripper holds still over frames 3-6, as an expert does at a grasp
        episode.proprio[4:7] = episode.proprio[3]
    write_shards(episodes, tmp_path / "set", episodes_per_shard=2, progress=False)
    raw = {e["index"]: episode for e, episode in iter_episodes(resolve_shards(tmp_path / "set"))}
    kept = {i: moving_frames(episode.proprio, 0.005, np.pi / 24, 0.005) for i, episode in raw.items()}
    assert all(not {4, 5, 6} & set(frames.tolist()) for frames in kept.values())
    datamodule = make_datamodule(tmp_path / "set", filter_frames=True, batch_size=3)
    codec = datamodule.action_codec
    for dataset, loader in ((datamodule.train_set, datamodule.train_dataloader()),
                            (datamodule.val_set, datamodule.val_dataloader())):  # fmt: skip
        assert dataset.num_windows == sum(len(kept[e]) for e in dataset.episodes)
        served = set()
        for batch in loader:
            for i, (episode, t) in enumerate(
                zip(batch[EPISODE_INDEX].tolist(), batch[FRAME_INDEX].tolist(), strict=True)
            ):
                served.add((episode, t))
                frames = kept[episode]
                row = int(np.flatnonzero(frames == t)[0])  # FRAME_INDEX is the recorded frame
                obs, action, _ = window_indices(len(frames), row, SPEC.obs_horizon, SPEC.action_horizon)
                # A kept frame's action is the command recorded just before the next kept frame.
                leading_on = np.append(frames[1:] - 1, frames[-1])
                decoded = codec.decode(batch[ACTION][i], batch[REFERENCE_POSE][i])
                assert torch.allclose(
                    decoded, torch.from_numpy(raw[episode].action[leading_on[action]]), atol=1e-5
                )
                proprio = codec.decode(batch[PROPRIO][i], batch[REFERENCE_POSE][i])
                assert torch.allclose(proprio, torch.from_numpy(raw[episode].proprio[frames[obs]]), atol=1e-5)
        assert served == {(e, int(t)) for e in dataset.episodes for t in kept[e]}
    with pytest.raises(ValueError, match="frame_filter_thresholds"):
        DemoDataModule(str(tmp_path / "set"), filter_frames=True, frame_filter_thresholds=(0.005, -1.0, 0.0))


def test_verify_shards_reads_poses_and_names_the_shard_and_episode(shard_dir, tmp_path):
    shard_set = resolve_shards(shard_dir)
    poses = verify_shards(shard_set, SPEC.cameras)
    assert sorted(poses) == list(range(NUM_EPISODES))
    episode = next(e for _, e in iter_episodes(shard_set))
    np.testing.assert_array_equal(poses[0][0], episode.proprio)
    np.testing.assert_array_equal(poses[0][1], episode.action)
    broken = shutil.copytree(shard_dir, tmp_path / "set")
    shard = broken / "shard-000001.tar"
    with tarfile.open(shard_dir / "shard-000001.tar") as source, tarfile.open(shard, "w") as target:
        for member in source.getmembers():
            if not member.name.endswith("proprio.npy") or member.name.startswith("ep000003"):
                target.addfile(member, source.extractfile(member))
    with pytest.raises(ShardError, match=r"shard-000001\.tar: episode ep000002 has no 'proprio\.npy'"):
        verify_shards(resolve_shards(broken), SPEC.cameras)


def _sliding_episode(num_frames=40, moving=30):
    """x moves 3 mm a frame for ``moving`` frames, then holds; y and z never move; each command is the
    next measured pose."""
    proprio = np.stack([_pose(x=0.003 * min(t, moving)) for t in range(num_frames)])
    action = np.concatenate([proprio[1:], proprio[-1:]])
    return Episode(
        frames={"fixed": np.zeros((num_frames, 8, 8, 3), np.uint8)},
        proprio=proprio,
        action=action,
        timestamps=np.arange(num_frames) / 10.0,
    )


@pytest.mark.parametrize("filter_frames", [False, True])
def test_default_reach_is_the_longest_served_move_whatever_the_frame_filter(tmp_path, filter_frames):
    write_shards([_sliding_episode(), _sliding_episode(moving=20)], tmp_path / "set", progress=False)
    spec = DataSpec(("fixed",), obs_horizon=1, action_horizon=4, image_size=8, resize_size=8)
    datamodule = make_datamodule(
        tmp_path / "set", filter_frames=filter_frames, spec=spec, val_episodes=0, color_jitter=False
    )
    served = torch.cat([batch[ACTION][..., :3] for batch in datamodule.train_dataloader()])
    # The filter serves moves of 6 mm between kept frames where the recording has 3 mm: the reach
    # follows, so the targets fill DDIM's clip range along x and none leaves it.
    assert served[..., 0].abs().max().item() == pytest.approx(1.0, abs=1e-5)
    # y and z never move: they get a scale all the same, and their targets stay zero.
    assert datamodule.action_codec.reach[1:].tolist() == pytest.approx([1e-3, 1e-3])
    assert served[..., 1:].abs().max().item() < 1e-3


def test_an_empty_pose_array_is_a_shard_error_naming_the_shard_and_episode(shard_dir, tmp_path):
    broken = shutil.copytree(shard_dir, tmp_path / "set")
    shard = broken / "shard-000001.tar"
    with tarfile.open(shard_dir / "shard-000001.tar") as source, tarfile.open(shard, "w") as target:
        for member in source.getmembers():
            if member.name == "ep000002.action.npy":
                member.size = 0  # a member whose write was cut off
            target.addfile(member, source.extractfile(member))
    with pytest.raises(ShardError, match=r"000001\.tar: episode ep000002 has an unreadable 'action\.npy'"):
        verify_shards(resolve_shards(broken), SPEC.cameras)
    with pytest.raises(ShardError, match=r"cannot read 'action\.npy'"):
        list(iter_episodes(resolve_shards(broken)))
