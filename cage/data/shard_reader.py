"""Reading episodes back from a shard set: raw tar records, decoded and checked against the manifest.

Every failure is a `ShardError` naming the shard and the episode key it came from. `cage.data.shards`
re-exports these functions.
"""

from __future__ import annotations

import io
import json
import tarfile
from collections.abc import Collection, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from webdataset import tariterators

from cage.data.episode import Episode
from cage.data.frame_codec import decode_jpeg, decode_png, jpeg_size
from cage.data.manifest import POSE_FILES, ShardError, ShardSet, check_cameras
from cage.data.tar_members import iter_members

__all__ = ["decode_record", "iter_episodes", "iter_records"]


def iter_records(shards: Iterable[Path], keys: Collection[str] | None = None) -> Iterator[dict[str, Any]]:
    """Raw tar samples (``__key__``, ``__url__``, file suffix -> bytes), skipping keys not in ``keys``.

    Files of skipped episodes are passed over without being extracted.
    """
    select = None if keys is None else (lambda name: name.partition(".")[0] in keys)
    for shard in shards:
        url = str(shard)
        files = ({"fname": name, "data": data, "__url__": url} for name, data in iter_members(shard, select))
        try:
            # lcase=False: camera names are case-sensitive parts of the file names.
            yield from tariterators.group_by_keys(files, lcase=False)
        except (tarfile.TarError, OSError, EOFError, ValueError) as exc:
            reason = exc.args[0] if exc.args else repr(exc)
            raise ShardError(f"{shard}: corrupt or truncated shard ({reason})") from exc


def iter_episodes(
    shard_set: ShardSet,
    keys: Collection[str] | None = None,
    cameras: Collection[str] | None = None,
    depth_cameras: Collection[str] | None = None,
) -> Iterator[tuple[dict[str, Any], Episode]]:
    """Decode episodes of a shard set, reading only the shards that hold them.

    Args:
        shard_set: the shards to read.
        keys: episode keys to decode (default: all of ``shard_set.episodes``); others are skipped.
        cameras: cameras whose frames to decode (default: all in the manifest).
        depth_cameras: cameras whose depth to decode (default: those of ``cameras`` with depth and
            intrinsics; depth without intrinsics cannot become points, and is refused when asked for).

    Yields:
        (manifest entry, Episode), shard by shard in file order.
    """
    entries = {e["key"]: e for e in shard_set.episodes}
    wanted = set(entries) if keys is None else set(keys)
    unknown = wanted - set(entries)
    if unknown:
        raise ShardError(
            f"{shard_set.manifest_path}: episodes {sorted(unknown)} are not in the selected shards"
        )
    for shard in shard_set.shards:
        expected = {key for key in wanted if entries[key]["shard"] == shard.name}
        if not expected:
            continue
        for record in iter_records([shard], frozenset(expected)):
            expected.discard(record["__key__"])
            entry = entries[record["__key__"]]
            yield entry, decode_record(record, shard_set, entry, cameras, depth_cameras)
        if expected:
            raise ShardError(
                f"{shard}: episodes {sorted(expected)} not found (truncated or incomplete shard?)"
            )


def decode_record(
    record: dict[str, Any],
    shard_set: ShardSet,
    entry: dict[str, Any],
    cameras: Collection[str] | None = None,
    depth_cameras: Collection[str] | None = None,
) -> Episode:
    """Decode one raw record into a validated Episode, checking it against the manifest."""
    where = f"{record.get('__url__')} [{record.get('__key__')}]"
    layout = shard_set.manifest["cameras"]
    cameras = list(layout) if cameras is None else list(cameras)
    if depth_cameras is None:  # a set with unusable depth (RH20T's, without intrinsics) still reads
        depth_cameras = [c for c in cameras if c in layout and layout[c]["depth"] and layout[c]["intrinsics"]]
    depth_cameras = list(depth_cameras)
    check_cameras(shard_set, cameras, depth_cameras)
    proprio, action, timestamps = (_load_npy(record, name, where) for name in POSE_FILES)
    if len(timestamps) != entry["num_frames"]:
        raise ShardError(
            f"{where}: {len(timestamps)} frames, {shard_set.manifest_path} says {entry['num_frames']}"
        )

    def frame(kind: str, camera: str, t: int, ext: str) -> bytes:
        name = f"{kind}.{camera}.{t:06d}.{ext}"
        if name not in record:
            raise ShardError(f"{where}: missing '{name}' (camera {camera!r} {kind} frame {t})")
        return record[name]

    def check_size(kind: str, camera: str, t: int, ext: str, shape: tuple[int, ...], size: list[int]) -> None:
        if list(shape[:2]) != list(size):
            raise ShardError(
                f"{where}: '{kind}.{camera}.{t:06d}.{ext}' is {shape[0]}x{shape[1]} (HxW) but "
                f"{shard_set.manifest_path} says {size[0]}x{size[1]} for camera {camera!r}"
            )

    def rgb(camera: str) -> np.ndarray:
        size = [layout[camera]["height"], layout[camera]["width"]]
        frames = np.empty((len(timestamps), *size, 3), np.uint8)  # each frame decoded in place
        for t in range(len(frames)):
            data = frame("rgb", camera, t, "jpg")
            try:
                shape = jpeg_size(data)
                if list(shape) == size:  # another size is named below, never decoded into the array
                    decode_jpeg(data, out=frames[t])
            except ValueError as exc:
                raise ShardError(f"{where}: cannot decode 'rgb.{camera}.{t:06d}.jpg' ({exc})") from exc
            check_size("rgb", camera, t, "jpg", shape, size)
        return frames

    def depth(camera: str) -> np.ndarray:
        size, frames = layout[camera]["depth_size"], []
        for t in range(len(timestamps)):
            try:
                array = decode_png(frame("depth", camera, t, "png"))
            except OSError as exc:
                raise ShardError(f"{where}: cannot decode 'depth.{camera}.{t:06d}.png' ({exc})") from exc
            check_size("depth", camera, t, "png", array.shape, size)
            frames.append(array)
        return np.stack(frames)

    episode = Episode(
        frames={c: rgb(c) for c in cameras},
        depth={c: depth(c) for c in depth_cameras},
        proprio=proprio,
        action=action,
        timestamps=timestamps,
        intrinsics=_calibration(record, "intrinsics", cameras, where),
        extrinsics=_calibration(record, "extrinsics", cameras, where),
        metadata=_load_metadata(record, where),
    )
    try:
        episode.validate()
    except ValueError as exc:
        raise ShardError(f"{where}: {exc}") from exc
    return episode


def _load_npy(record: dict[str, Any], name: str, where: str) -> np.ndarray:
    if name not in record:
        raise ShardError(f"{where}: missing '{name}'")
    try:
        return np.load(io.BytesIO(record[name]), allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:  # EOFError: an empty member
        raise ShardError(f"{where}: cannot read '{name}' ({exc})") from exc


def _load_metadata(record: dict[str, Any], where: str) -> dict[str, Any]:
    try:
        metadata = json.loads(record.get("metadata.json", b"{}"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise ShardError(f"{where}: cannot read 'metadata.json' ({exc})") from exc
    if not isinstance(metadata, dict):
        raise ShardError(f"{where}: 'metadata.json' holds a {type(metadata).__name__}, not an object")
    return metadata


def _calibration(record: dict[str, Any], kind: str, cameras: list[str], where: str) -> dict[str, np.ndarray]:
    return {c: _load_npy(record, f"{kind}.{c}.npy", where) for c in cameras if f"{kind}.{c}.npy" in record}
