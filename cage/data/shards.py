"""Episode shards: WebDataset tar files plus a ``manifest.json`` beside them.

Layout of a shard set (one tar sample per episode, keyed ``ep000123``)::

    out_dir/
      manifest.json          cameras, fps, episodes, statistics (see `write_shards`)
      shard-000000.tar       ep000000.rgb.<camera>.000000.jpg ... one JPEG per camera and frame
                             ep000000.depth.<camera>.000000.png ... 16-bit PNG, millimetres (optional)
                             ep000000.{proprio,action,timestamps}.npy
                             ep000000.{intrinsics,extrinsics}.<camera>.npy (optional)
                             ep000000.metadata.json

Writing is atomic at the level of the set: everything is written into a staging folder and renamed
into place, the manifest last, so a folder with a manifest always holds a complete set. Reading goes
through webdataset's tar iterators; every failure names the file (and the episode key) it came from.
This module writes; reading lives in `cage.data.shard_reader` and the manifest side (loading, shard
selection, header checks) in `cage.data.manifest`, both re-exported here; the frames' codecs in
`cage.data.frame_codec`.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Collection, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from webdataset.writer import TarWriter

from cage.data.episode import Episode
from cage.data.frame_codec import encode_jpeg, encode_png
from cage.data.manifest import (
    DEPTH_SCALE,
    FORMAT,
    MANIFEST_NAME,
    WRITER_VERSION,
    RunningStats,
    ShardError,
    ShardSet,
    load_manifest,
    resolve_shards,
    verify_shards,
)
from cage.data.shard_reader import decode_record, iter_episodes, iter_records
from cage.utils import progress_bar

__all__ = [
    "SHARD_NAME",
    "ShardError",
    "ShardSet",
    "camera_layout",
    "decode_record",
    "iter_episodes",
    "iter_records",
    "layout_difference",
    "load_manifest",
    "resolve_shards",
    "verify_shards",
    "write_shards",
]

SHARD_NAME = "shard-{:06d}.tar"
SHARD_FILE = re.compile(r"shard-\d{6,}\.tar")  # the names SHARD_NAME gives


# ----------------------------------------------------------------------------------------------- writing


def write_shards(
    episodes: Iterable[Episode],
    out_dir: str | os.PathLike,
    episodes_per_shard: int = 10,
    fps: float = 10.0,
    jpeg_quality: int = 95,
    progress: bool = True,
    overwrite: bool = False,
    source: Mapping[str, Any] | None = None,
) -> Path:
    """Write episodes as a WebDataset shard set with its manifest.

    Every episode is validated and must have the same cameras, image sizes and depth/calibration
    layout as the first. The manifest holds: ``format``, ``writer_version``, ``fps``, ``jpeg_quality``,
    ``depth_scale``, ``cameras`` (camera -> height, width, depth, depth_size, intrinsics, extrinsics, and
    ``camera_to_base``: the 4x4 extrinsics when every episode has the same, else null),
    ``num_episodes``, ``num_frames``, ``shards`` (file, num_episodes, num_frames), ``episodes`` (index,
    key, shard, num_frames), ``stats`` (action / proprio -> min, max, mean, std per dimension) and, when
    given, ``source``.

    Args:
        episodes: the episodes, in order (their position becomes the episode index).
        out_dir: folder of the shard set (created if needed).
        episodes_per_shard: episodes per tar file.
        fps: nominal frame rate of the recordings.
        jpeg_quality: JPEG quality of the RGB frames.
        progress: show a progress bar.
        overwrite: replace an existing shard set in ``out_dir`` (only once the new one is complete).
        source: what made the episodes (JSON values), e.g. the simulator's generator with its expert's
            revision, which a study checks before it reuses the set (`cage.study.runner.ensure_data`).

    Returns:
        Path of the written ``manifest.json``.
    """
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard=}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive frame rate, got {fps=}")
    if source is not None:
        try:
            source = json.loads(json.dumps(dict(source), allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"source must map names to JSON values, got {source!r} ({exc})") from exc
    out = Path(out_dir)
    existing = _existing_set(out)
    if existing and not overwrite:
        raise FileExistsError(
            f"{out} already holds a shard set ({existing[0].name}, ...); pass overwrite=True"
        )
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=out))
    try:
        manifest = _write_staged(episodes, staging, episodes_per_shard, fps, jpeg_quality, progress, source)
        for old in existing:
            old.unlink()  # the manifest first: a set without one is visibly incomplete, never mixed
        for shard in manifest["shards"]:
            os.replace(staging / shard["file"], out / shard["file"])
        os.replace(staging / MANIFEST_NAME, out / MANIFEST_NAME)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if created and not any(out.iterdir()):
            out.rmdir()
    return out / MANIFEST_NAME


def _existing_set(out: Path) -> list[Path]:
    """The files of a shard set already in ``out``, its manifest first: the manifest, the shards it names
    and any file named as this writer names shards (a set whose write was cut short). Other files in the
    folder are not the set's: an overwrite leaves them alone."""
    if not out.is_dir():
        return []
    manifest = out / MANIFEST_NAME
    shards = {path for path in out.glob("shard-*.tar") if SHARD_FILE.fullmatch(path.name)}
    if manifest.is_file():
        try:
            named = [shard["file"] for shard in json.loads(manifest.read_text())["shards"]]
        except (OSError, ValueError, KeyError, TypeError):
            named = []  # an unreadable manifest: the files named as shards are the set's
        shards |= {out / name for name in named if isinstance(name, str) and (out / name).parent == out}
        return [manifest, *sorted(path for path in shards if path.is_file())]
    return sorted(shards)


def _write_staged(
    episodes, staging: Path, per_shard: int, fps: float, quality: int, progress: bool, source: dict | None
) -> dict:
    total = len(episodes) if isinstance(episodes, Collection) else None
    layout: dict | None = None
    entries: list[dict] = []
    stats = {"action": RunningStats(), "proprio": RunningStats()}
    calibration: dict[str, set[tuple[float, ...]]] = {}  # camera -> distinct extrinsics over the episodes
    writer: TarWriter | None = None
    try:
        for index, episode in enumerate(
            progress_bar(episodes, total=total, disable=not progress, desc="writing shards", unit="episode")
        ):
            try:
                episode.validate()
            except ValueError as exc:
                raise ValueError(f"episode {index}: {exc}") from exc
            cameras = camera_layout(episode)
            if layout is None:
                layout = cameras
            elif cameras != layout:
                raise ValueError(
                    f"episode {index}: cameras {cameras} differ from episode 0's {layout}; every episode of "
                    "a shard set needs the same cameras, image sizes, depth and calibration"
                )
            key, shard = f"ep{index:06d}", SHARD_NAME.format(index // per_shard)
            if index % per_shard == 0:
                if writer is not None:
                    writer.close()
                # Whole seconds: a float mtime (webdataset's default) makes tarfile add a PAX header to every
                # member, which doubles the tar parsing of each read.
                writer = TarWriter(str(staging / shard), encoder=False, mtime=int(time.time()))
            writer.write({"__key__": key, **_encode_episode(episode, quality)})
            entries.append({"index": index, "key": key, "shard": shard, "num_frames": episode.num_frames})
            stats["action"].update(episode.action)
            stats["proprio"].update(episode.proprio)
            for camera, matrix in episode.extrinsics.items():
                calibration.setdefault(camera, set()).add(tuple(np.asarray(matrix, np.float64).ravel()))
    finally:
        if writer is not None:
            writer.close()
    if layout is None:
        raise ValueError("write_shards: no episodes to write")
    for camera, fields in layout.items():
        # The calibration deployment falls back on (e.g. to map camera-frame actions to the robot base):
        # recorded only when every episode agrees on it.
        matrices = calibration.get(camera, set())
        fields["camera_to_base"] = (
            np.reshape(next(iter(matrices)), (4, 4)).tolist() if len(matrices) == 1 else None
        )
    shards: dict[str, dict] = {}
    for entry in entries:
        shard = shards.setdefault(
            entry["shard"], {"file": entry["shard"], "num_episodes": 0, "num_frames": 0}
        )
        shard["num_episodes"] += 1
        shard["num_frames"] += entry["num_frames"]
    manifest = {
        "format": FORMAT,
        "writer_version": WRITER_VERSION,
        "fps": float(fps),
        "jpeg_quality": int(quality),
        "depth_scale": DEPTH_SCALE,
        "cameras": layout,
        "num_episodes": len(entries),
        "num_frames": sum(e["num_frames"] for e in entries),
        "shards": list(shards.values()),
        "episodes": entries,
        "stats": {name: s.to_dict() for name, s in stats.items()},
        **({"source": source} if source is not None else {}),
    }
    (staging / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2))
    return manifest


def camera_layout(episode: Episode) -> dict[str, dict[str, Any]]:
    """Camera -> what the manifest records of it: image size, depth and its size, which calibration.

    Every episode of a set must have the same; a converter compares each episode's with its first kept
    one's (`layout_difference`) to drop a mismatch with its reason rather than fail in `write_shards`.
    """
    layout = {}
    for camera, frames in episode.frames.items():
        depth = episode.depth.get(camera)
        layout[camera] = {
            "height": int(frames.shape[1]),
            "width": int(frames.shape[2]),
            "depth": depth is not None,
            "depth_size": None if depth is None else [int(depth.shape[1]), int(depth.shape[2])],
            "intrinsics": camera in episode.intrinsics,
            "extrinsics": camera in episode.extrinsics,
        }
    return layout


def layout_difference(
    layout: dict[str, dict[str, Any]], first: dict[str, dict[str, Any]] | None
) -> str | None:
    """What differs between two `camera_layout` results, in words ("fixed.height is 480, not 720; ...");
    None if nothing, or if there is no ``first`` to differ from."""
    if first is None:
        return None
    if set(layout) != set(first):
        return f"cameras are {sorted(layout)}, not {sorted(first)}"
    changes = [
        f"{camera}.{name} is {value}, not {first[camera][name]}"
        for camera, fields in layout.items()
        for name, value in fields.items()
        if value != first[camera][name]
    ]
    return "; ".join(changes) or None


def _encode_episode(episode: Episode, quality: int) -> dict[str, bytes]:
    files: dict[str, bytes] = {}
    for camera, frames in episode.frames.items():
        for t, frame in enumerate(frames):
            files[f"rgb.{camera}.{t:06d}.jpg"] = encode_jpeg(frame, quality)
    for camera, depth in episode.depth.items():
        for t, frame in enumerate(depth):
            files[f"depth.{camera}.{t:06d}.png"] = encode_png(frame)
    for name, array in (
        ("proprio", episode.proprio),
        ("action", episode.action),
        ("timestamps", episode.timestamps),
    ):
        files[f"{name}.npy"] = _npy_bytes(array)
    for camera, matrix in episode.intrinsics.items():
        files[f"intrinsics.{camera}.npy"] = _npy_bytes(matrix)
    for camera, matrix in episode.extrinsics.items():
        files[f"extrinsics.{camera}.npy"] = _npy_bytes(matrix)
    files["metadata.json"] = json.dumps(episode.metadata).encode()
    return files


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()
