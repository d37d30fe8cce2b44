"""The metadata side of a shard set: ``manifest.json``, shard selection and integrity checks.

`cage.data.shards` writes episodes and `cage.data.shard_reader` decodes them; this module knows what a shard
set contains without reading any image: which cameras (with sizes, depth, calibration), which episodes in
which shard, and the action / proprio statistics. Every error names the manifest or shard file and the field.
"""

from __future__ import annotations

import collections
import glob
import io
import json
import os
import tarfile
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import braceexpand
import numpy as np

FORMAT = "cage.episode-shards"
WRITER_VERSION = 1
MANIFEST_NAME = "manifest.json"
DEPTH_SCALE = 1000.0  # depth units per metre: uint16 millimetres
POSE_FILES = ("proprio.npy", "action.npy", "timestamps.npy")


class ShardError(ValueError):
    """A manifest, shard or record that cannot be used; the message names the file and the field."""


class RunningStats:
    """Per-dimension min / max / mean / std over all frames, accumulated in float64."""

    def __init__(self) -> None:
        self.count, self.sum, self.sumsq = 0, 0.0, 0.0
        self.min, self.max = np.inf, -np.inf

    def update(self, x: np.ndarray) -> None:
        x = x.astype(np.float64)
        self.count += len(x)
        self.sum = self.sum + x.sum(0)
        self.sumsq = self.sumsq + (x * x).sum(0)
        self.min, self.max = np.minimum(self.min, x.min(0)), np.maximum(self.max, x.max(0))

    def to_dict(self) -> dict[str, list[float]]:
        mean = self.sum / self.count
        std = np.sqrt(np.maximum(self.sumsq / self.count - mean * mean, 0.0))
        return {
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "mean": mean.tolist(),
            "std": std.tolist(),
        }


_MANIFEST_FIELDS = ("format", "writer_version", "fps", "depth_scale", "cameras", "num_episodes", "num_frames")
_NESTED_FIELDS = {
    "cameras": ("height", "width", "depth", "depth_size", "intrinsics", "extrinsics"),
    "shards": ("file", "num_episodes"),
    "episodes": ("index", "key", "shard", "num_frames"),
}


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """Read and check a ``manifest.json``; a missing or inconsistent field raises `ShardError`."""
    path = Path(path)
    if not path.is_file():
        raise ShardError(f"{path}: no manifest here (a shard set is written with its manifest.json last)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ShardError(f"{path}: unreadable manifest ({exc})") from exc

    def missing(field: str) -> ShardError:
        return ShardError(f"{path}: manifest is missing field '{field}'")

    for field in (*_MANIFEST_FIELDS, *_NESTED_FIELDS, "stats"):
        if field not in manifest:
            raise missing(field)
    if manifest["format"] != FORMAT or manifest["writer_version"] > WRITER_VERSION:
        raise ShardError(
            f"{path}: format {manifest['format']!r} v{manifest['writer_version']} is not {FORMAT!r} "
            f"v<={WRITER_VERSION}"
        )
    for group, fields in _NESTED_FIELDS.items():
        items = manifest[group].items() if isinstance(manifest[group], dict) else enumerate(manifest[group])
        for name, item in items:
            for field in fields:
                if field not in item:
                    raise missing(f"{group}.{name}.{field}")
    for name in ("action", "proprio"):
        for field in ("min", "max", "mean", "std"):
            if field not in manifest["stats"].get(name, {}):
                raise missing(f"stats.{name}.{field}")
            if len(manifest["stats"][name][field]) != 10:
                raise ShardError(f"{path}: field 'stats.{name}.{field}' must have 10 values")
    if not isinstance(manifest.get("source", {}), dict):
        raise ShardError(f"{path}: field 'source' must be an object, got {manifest['source']!r}")
    counts = (len(manifest["episodes"]), sum(e["num_frames"] for e in manifest["episodes"]))
    if counts != (manifest["num_episodes"], manifest["num_frames"]):
        raise ShardError(
            f"{path}: 'num_episodes'/'num_frames' ({manifest['num_episodes']}, {manifest['num_frames']}) "
            f"contradict the 'episodes' list {counts}"
        )
    return manifest


@dataclass(frozen=True)
class ShardSet:
    """Some or all shards of one shard set, with the set's manifest.

    Attributes:
        manifest_path: the ``manifest.json`` beside the shards.
        manifest: its checked content.
        shards: the selected shard files, in order.
    """

    manifest_path: Path
    manifest: dict[str, Any]
    shards: tuple[Path, ...]

    @property
    def episodes(self) -> list[dict[str, Any]]:
        """Manifest entries of the episodes held by the selected shards, by index."""
        names = {shard.name for shard in self.shards}
        return sorted((e for e in self.manifest["episodes"] if e["shard"] in names), key=lambda e: e["index"])


def resolve_shards(shards: str | os.PathLike) -> ShardSet:
    """Resolve a ``data.shards`` value: a folder (or its manifest.json), a glob, a brace pattern or one tar.

    Examples: ``data/pick``, ``data/pick/shard-*.tar``, ``data/pick/shard-{000000..000003}.tar``. The
    manifest is always the one in the shards' folder.
    """
    text = os.fspath(shards)
    path = Path(text).expanduser()
    if path.name == MANIFEST_NAME:
        path = path.parent
    if path.is_dir():
        manifest_path = path / MANIFEST_NAME
        manifest = load_manifest(manifest_path)
        files = [path / s["file"] for s in manifest["shards"]]
    else:
        if "{" in text:
            files = [Path(p).expanduser() for p in braceexpand.braceexpand(text)]
        elif glob.has_magic(text):
            files = sorted(Path(p) for p in glob.glob(os.path.expanduser(text)))
            if not files:
                raise ShardError(f"{text}: no shard file matches")
        else:
            if not path.exists():
                raise ShardError(f"{text} does not exist (data.shards: a shard folder, a glob or a pattern)")
            files = [path]
        folders = sorted({str(f.parent) for f in files})
        if len(folders) != 1:
            raise ShardError(f"{text}: shards from several folders {folders}; one shard set per folder")
        manifest_path = files[0].parent / MANIFEST_NAME
        manifest = load_manifest(manifest_path)
        listed = {s["file"] for s in manifest["shards"]}
        for file in files:
            if file.name not in listed:
                raise ShardError(f"{file}: not a shard of {manifest_path} (it lists {sorted(listed)})")
    for file in files:
        if not file.is_file():
            raise ShardError(f"{file}: shard file not found (listed in {manifest_path})")
    return ShardSet(manifest_path, manifest, tuple(files))


def check_cameras(shard_set: ShardSet, cameras: Collection[str], depth_cameras: Collection[str] = ()) -> None:
    """Raise `ShardError` naming the manifest and the camera if the data lacks a camera or its depth."""
    layout = shard_set.manifest["cameras"]
    for camera in cameras:
        if camera not in layout:
            raise ShardError(
                f"{shard_set.manifest_path}: no camera {camera!r} in the data (has {list(layout)})"
            )
    for camera in depth_cameras:
        if camera not in layout or not (layout[camera]["depth"] and layout[camera]["intrinsics"]):
            raise ShardError(
                f"{shard_set.manifest_path}: camera {camera!r} has no depth with intrinsics in the data "
                f"(cameras with depth: {[c for c in layout if layout[c]['depth']]})"
            )


def check_action_frame(shard_set: ShardSet, camera: str) -> None:
    """Raise `ShardError` naming the manifest if ``camera`` cannot be an action frame (no extrinsics)."""
    layout = shard_set.manifest["cameras"]
    if camera not in layout or not layout[camera]["extrinsics"]:
        raise ShardError(
            f"{shard_set.manifest_path}: action_frame {camera!r} needs that camera's camera-to-base "
            f"extrinsics, which the data lacks (cameras with extrinsics: "
            f"{[c for c in layout if layout[c]['extrinsics']]})"
        )


def manifest_camera_to_base(manifest: dict[str, Any], camera: str) -> np.ndarray | None:
    """The (4, 4) camera-to-base extrinsics every episode shares, or None (none recorded, or they differ)."""
    matrix = manifest["cameras"].get(camera, {}).get("camera_to_base")  # absent in sets from before it
    return None if matrix is None else np.asarray(matrix, dtype=np.float64)


WORKSPACE_MARGIN = 0.05  # m around the demonstrations' poses: the default normalization box


def demonstration_box(
    manifest: dict[str, Any], margin: float = WORKSPACE_MARGIN
) -> tuple[np.ndarray, np.ndarray]:
    """The robot-frame box (low, high) around every recorded TCP pose and command, widened by ``margin``."""
    stats = manifest["stats"]
    low = np.minimum(stats["proprio"]["min"][:3], stats["action"]["min"][:3]) - margin
    high = np.maximum(stats["proprio"]["max"][:3], stats["action"]["max"][:3]) + margin
    return np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)


def box_in_camera_frame(
    shard_set: ShardSet, camera: str, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The axis-aligned box, in ``camera``'s frame, around a robot-frame box (it contains every pose).

    Raises `ShardError` when the manifest has no single calibration for the camera.
    """
    camera_to_base = manifest_camera_to_base(shard_set.manifest, camera)
    if camera_to_base is None:
        raise ShardError(
            f"{shard_set.manifest_path}: no single camera_to_base for {camera!r} (the episodes' calibrations "
            "differ, or the set predates it): give data.workspace_low / workspace_high in the camera frame"
        )
    corners = np.array(np.meshgrid(*zip(low, high, strict=True), indexing="ij")).reshape(3, -1)  # (3, 8)
    base_to_camera = np.linalg.inv(camera_to_base)
    in_camera = base_to_camera[:3, :3] @ corners + base_to_camera[:3, 3:]
    return in_camera.min(axis=1), in_camera.max(axis=1)


def verify_shards(
    shard_set: ShardSet, cameras: Collection[str], depth_cameras: Collection[str] = ()
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Cheap integrity check before training: read only the tar headers and compare them to the manifest.

    Catches a truncated or corrupt tar, a missing episode, and an episode missing frames of a camera
    (or depth) that the spec asks for, without decoding any image. The small ``proprio.npy`` and
    ``action.npy`` members are read in the same pass, for planning from poses (the frame filter, the
    chunks' reach) without a second scan of the tars.

    Returns:
        episode index -> float32 (T, 10) proprio and (T, 10) actions of the selected episodes.
    """
    poses: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for shard in shard_set.shards:
        entries = [e for e in shard_set.episodes if e["shard"] == shard.name]
        try:
            with tarfile.open(shard, "r:") as tar:
                names = tar.getnames()
                by_name = {member.name: member for member in tar.getmembers()}
                raw = {
                    name: tar.extractfile(by_name[name]).read()
                    for e in entries
                    for file in ("proprio", "action")
                    if (name := f"{e['key']}.{file}.npy") in by_name
                }
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise ShardError(f"{shard}: corrupt or truncated tar ({exc})") from exc
        members = _count_members(names)
        for entry in entries:
            key, num_frames = entry["key"], entry["num_frames"]
            for file in (*POSE_FILES, *(f"intrinsics.{c}.npy" for c in depth_cameras)):
                if not members[(key, file)]:
                    raise ShardError(f"{shard}: episode {key} has no '{file}' (truncated or incomplete?)")
            wanted = [f"rgb.{c}" for c in cameras] + [f"depth.{c}" for c in depth_cameras]
            for stream in wanted:
                if members[(key, stream)] != num_frames:
                    raise ShardError(
                        f"{shard}: episode {key} has {members[(key, stream)]} '{stream}' frames; the spec "
                        f"needs them and {shard_set.manifest_path} says {num_frames}"
                    )
            arrays = []
            for file in ("proprio.npy", "action.npy"):
                try:
                    array = np.load(io.BytesIO(raw[f"{key}.{file}"]), allow_pickle=False)
                except (ValueError, EOFError) as exc:  # EOFError: an empty member
                    raise ShardError(f"{shard}: episode {key} has an unreadable '{file}' ({exc})") from exc
                if array.shape != (num_frames, 10):
                    raise ShardError(
                        f"{shard}: episode {key} '{file}' has shape {array.shape}; "
                        f"{shard_set.manifest_path} says {num_frames} frames of 10 values"
                    )
                arrays.append(array)
            poses[entry["index"]] = (arrays[0], arrays[1])
    return poses


def _count_members(names: list[str]) -> collections.Counter[tuple[str, str]]:
    """(episode key, file) -> count, with per-frame images counted per stream ("rgb.<camera>")."""
    counts: collections.Counter[tuple[str, str]] = collections.Counter()
    for name in names:
        key, _, file = name.partition(".")
        if file.startswith(("rgb.", "depth.")):
            file = file.rsplit(".", 2)[0]  # "rgb.fixed.000012.jpg" -> "rgb.fixed"
        counts[(key, file)] += 1
    return counts
