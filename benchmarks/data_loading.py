"""Data loading: `DemoDataModule` against a loader that decodes each window's frames, and raw JPEG decode.

All three on the same shards (synthetic episodes written here, two cameras with JPEG frames), in one
process (samples/s per DataLoader worker), at the paper's window: T_o 4, T_a 20, frames resized to 256,
224 crops, colour jitter:

- ``DemoDataModule``: each episode's frames decoded and resized once per pass, windows cut from them,
  augmented in the loader (``augment_on="loader"``, what a CPU fit does);
- ``DemoDataModule``, augmentation after the transfer (``augment_on="device"``, what a GPU fit does): the
  loader only decodes; the augmentation's own cost per batch on ``--device`` is reported beside it;
- per-window: the same stream, augmentation and collation, but every window decodes and resizes its own
  T_o frames per camera (each frame then T_o times per pass, as a map-style dataset of windows does);
- raw decode: only JPEG decoding of every frame, with the loader's decoder
  (`cage.data.frame_codec.decode_jpeg`), as samples/s of one new frame per camera and window (a pass has
  about one window per frame).

Each rate is the median of ``--rounds`` whole passes, the loaders taking turns within a round.

    python benchmarks/data_loading.py [--episodes 12] [--frames 60] [--image_size 320] [--rounds 3]
        [--device cuda]
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cage.data.augment import preprocess_frames
from cage.data.datamodule import DemoDataModule
from cage.data.frame_codec import decode_jpeg
from cage.data.shards import iter_records
from cage.data.sources.synthetic import write_synthetic
from cage.data.spec import DataSpec
from cage.data.stream import WindowStream
from cage.data.windows import DecodedEpisode

from machine import RunConditions, describe

SPEC = DataSpec(
    cameras=("fixed", "in_hand"), obs_horizon=4, action_horizon=20, image_size=224, resize_size=256
)


class FramesOnDemand:
    """A camera's frames that decode and resize the rows asked for, each time they are asked for."""

    def __init__(self, jpegs: list[bytes], resize_size: int) -> None:
        self.jpegs, self.resize_size = jpegs, resize_size

    def __getitem__(self, rows: slice) -> torch.Tensor:  # `take_frames`'s consecutive rows
        return self.index_select(0, torch.arange(len(self.jpegs))[rows])

    def is_contiguous(self, memory_format: torch.memory_format = torch.contiguous_format) -> bool:
        return memory_format == torch.contiguous_format  # what `take_frames` asks: use index_select

    def index_select(self, dim: int, rows: torch.Tensor) -> torch.Tensor:
        return preprocess_frames(np.stack([decode_jpeg(self.jpegs[int(r)]) for r in rows]), self.resize_size)


class PerWindowStream(WindowStream):
    """`WindowStream` whose windows decode their own frames (`FramesOnDemand`)."""

    def _decoded_windows(self, part):
        wanted: dict[int, list[int]] = {}
        for episode, t in part:
            wanted.setdefault(episode, []).append(t)
        keys = {self._entries[e]["key"]: e for e in wanted}
        for record in iter_records(self.shard_set.shards, set(keys)):
            index = keys[record["__key__"]]
            frames, size = self._entries[index]["num_frames"], SPEC.resize_size
            proprio = torch.from_numpy(np.load(io.BytesIO(record["proprio.npy"])))
            episode = DecodedEpisode(
                index=index,
                images={
                    c: FramesOnDemand([record[f"rgb.{c}.{t:06d}.jpg"] for t in range(frames)], size)
                    for c in SPEC.cameras
                },
                proprio=proprio,
                action=torch.from_numpy(np.load(io.BytesIO(record["action.npy"]))),
                depth={}, depth_scale=1000.0, intrinsics={}, extrinsics={},
                recorded_frames=torch.arange(frames),
            )  # fmt: skip
            for t in wanted[index]:
                yield episode, t


def samples_per_second(loader: Any) -> float:
    """Samples per second over one whole pass, from the start: the shuffle buffer fills with decoded
    episodes before the first batch, so a pass timed from its first batch on would skip the decoding."""
    start = time.perf_counter()
    samples = sum(len(batch["action"]) for batch in loader)
    return samples / (time.perf_counter() - start)


def augmentation_ms_per_batch(datamodule: DemoDataModule, device: str, batches: int) -> float:
    """Milliseconds of `DemoDataModule.on_after_batch_transfer` per batch already on ``device``."""
    iterator = iter(datamodule.train_dataloader())
    moved = [_to(next(iterator), device) for _ in range(batches + 1)]
    datamodule.on_after_batch_transfer(moved.pop(), 0)  # warm-up
    _synchronize(device)
    start = time.perf_counter()
    for batch in moved:
        datamodule.on_after_batch_transfer(batch, 0)
    _synchronize(device)
    return (time.perf_counter() - start) / batches * 1000.0


def _to(batch: Any, device: str) -> Any:
    if isinstance(batch, dict):
        return {key: _to(value, device) for key, value in batch.items()}
    return batch.to(device) if isinstance(batch, torch.Tensor) else batch


def _synchronize(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def raw_decode(shards: Path, limit: int) -> float:
    """JPEG frames decoded per second (every camera), over the first ``limit`` frames of the shards."""
    jpegs = [v for record in iter_records(sorted(shards.glob("*.tar"))) for k, v in record.items()
             if k.startswith("rgb.") and k.endswith(".jpg")][:limit]  # fmt: skip
    start = time.perf_counter()
    for data in jpegs:
        decode_jpeg(data)
    return len(jpegs) / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--image_size", type=int, default=320, help="side of the recorded frames")
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument("--batches", type=int, default=20, help="batches the device augmentation is timed on")
    parser.add_argument("--rounds", type=int, default=3, help="passes of each loader (medians reported)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (one loader worker's share)")
    parser.add_argument("--device", default="cpu", help="where augment_on='device' augments (cpu, cuda)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        shards = Path(tmp) / "shards"
        print(f"writing {args.episodes} synthetic episodes, {args.frames} frames at {args.image_size} px")
        write_synthetic(str(shards), args.episodes, args.frames, args.image_size, seed=0)
        datamodules = {
            where: DemoDataModule(str(shards), batch_size=args.batch_size, num_workers=0, val_episodes=0,
                                  spec=SPEC, augment_on=where)
            for where in ("loader", "device")
        }  # fmt: skip
        for datamodule in datamodules.values():
            datamodule.setup("fit")
        stream = datamodules["loader"].train_set
        per_window_stream = PerWindowStream(
            stream.shard_set, stream.episodes, SPEC, stream.codec, args.batch_size,
            shuffle=True, augmenter=stream.augmenter, seed=stream.seed,
        )  # fmt: skip
        torch_loader = torch.utils.data.DataLoader(per_window_stream, batch_size=None, num_workers=0)
        frames = args.episodes * args.frames * len(SPEC.cameras)
        passes = {
            "DemoDataModule, augmenting in the loader": lambda: samples_per_second(
                datamodules["loader"].train_dataloader()
            ),
            "DemoDataModule, augmenting on the device (the loader's part)": lambda: samples_per_second(
                datamodules["device"].train_dataloader()
            ),
            "per-window decode": lambda: samples_per_second(torch_loader),
            "raw JPEG decode": lambda: raw_decode(shards, frames) / len(SPEC.cameras),
        }
        # Each round times every loader once, in turn, so that a change of the machine's speed (a shared
        # machine's varies by 1.5x within minutes) reaches all alike; the table reports medians.
        rounds: dict[str, list[float]] = {name: [] for name in passes}
        conditions = RunConditions()
        for _ in range(args.rounds):
            for name, one_pass in passes.items():
                rounds[name].append(one_pass())
        augmentation_ms = augmentation_ms_per_batch(datamodules["device"], args.device, args.batches)
        machine = conditions.record()
    rates = {name: statistics.median(values) for name, values in rounds.items()}
    in_loader, on_device, per_window, raw = rates.values()
    ratios = {
        "DemoDataModule (device augmentation) / per-window": on_device / per_window,
        "DemoDataModule (device augmentation) / raw decode": on_device / raw,
        "DemoDataModule (loader augmentation) / per-window": in_loader / per_window,
    }
    lines = [
        f"Data loading, samples/s in one process ({args.threads} torch thread), T_o 4, 2 cameras, "
        f"{args.image_size} px JPEG frames -> 256 -> 224 crops, colour jitter, batch {args.batch_size}; "
        f"median of {args.rounds} passes each; {machine['cpu']}, {describe(machine)}.",
        "",
        "| loader | samples/s |",
        "|---|---:|",
        *(f"| {name} | {rate:.1f} |" for name, rate in rates.items()),
        "",
        f"Augmentation after the transfer, on {args.device}: {augmentation_ms:.1f} ms per batch of "
        f"{args.batch_size} ({args.batch_size / augmentation_ms * 1000:.0f} samples/s).",
        "",
        *(f"{name}: {value:.2f}" for name, value in ratios.items()),
    ]
    table = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "data_loading.md").write_text(table)
    record = {
        **vars(args),
        "out": str(args.out),
        "samples_per_s": rates,
        "samples_per_s_by_round": rounds,
        "ratios": ratios,
        "device_augmentation_ms_per_batch": augmentation_ms,
        "machine": machine,
    }
    (args.out / "data_loading.json").write_text(json.dumps(record, indent=2))
    print(table)


if __name__ == "__main__":
    main(sys.argv[1:])
