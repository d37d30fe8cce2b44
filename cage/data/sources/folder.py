"""A plain folder of episodes, the layout any rig can write: ``cage data convert folder``.

::

    ROOT/
      <episode>/                 one folder per episode (any name; converted in sorted order)
        <camera>/<index>.jpg     RGB frames, one folder per camera, ``index`` 0 .. T-1 (.jpg or .png)
        proprio.npy              float (T, 10): measured TCP xyz (m), rot6d (first two rows of the
                                 rotation matrix), gripper width (m), in the robot base frame
        action.npy               float (T, 10): the commanded pose and width, the same layout
        timestamps.npy           optional float (T,) seconds (default: index / fps)
        cameras.json             optional {"<camera>": {"intrinsics": 3x3, "extrinsics": 4x4 camera-to-base}}
        metadata.json            optional, any JSON object (kept as the episode's metadata)

``.npy`` files are read with ``allow_pickle=False``. An episode that cannot be converted (a missing
camera or frame, a corrupt image, an array of the wrong shape, NaN, image sizes or cameras.json entries
unlike the first kept episode's) is dropped with its reason, printed and kept in ``conversion.json``
beside the manifest (``strict`` stops at the first instead); a root without episodes is one error naming it.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cage.data.episode import CAMERA_NAME, Episode
from cage.data.shards import camera_layout, layout_difference
from cage.data.sources.files import IMAGE_SUFFIXES, read_rgb_frames
from cage.data.sources.report import write_converted, write_report
from cage.utils import progress_bar, read_json_object

POSE_FILES = ("proprio.npy", "action.npy")
CALIBRATION_SHAPES = {"intrinsics": (3, 3), "extrinsics": (4, 4)}  # cameras.json: camera -> kind -> rows


class FolderEpisodeError(ValueError):
    """One episode folder that cannot be converted; the message names the file."""


def read_episode_folder(folder: Path, cameras: list[str], fps: float) -> Episode:
    """One episode folder of the plain layout as a validated `Episode`.

    Raises:
        FolderEpisodeError: naming the file that is missing, unreadable or inconsistent.
    """
    proprio, action = (_array(folder / name, ndim=2) for name in POSE_FILES)
    num_frames = len(proprio)
    if num_frames == 0:
        raise FolderEpisodeError(f"{folder / POSE_FILES[0]}: no poses (an episode needs at least one frame)")
    for name, poses in zip(POSE_FILES, (proprio, action), strict=True):
        if poses.shape != (num_frames, 10):
            raise FolderEpisodeError(
                f"{folder / name}: shape {poses.shape}, expected ({num_frames}, 10) (xyz, rot6d, width)"
            )
    timestamps = np.arange(num_frames, dtype=np.float64) / fps
    if (folder / "timestamps.npy").is_file():
        timestamps = _array(folder / "timestamps.npy", ndim=1).astype(np.float64)
        if len(timestamps) != num_frames:
            raise FolderEpisodeError(
                f"{folder / 'timestamps.npy'}: {len(timestamps)} timestamps for {num_frames} poses"
            )
    calibration = _cameras_json(folder / "cameras.json", cameras)
    metadata: dict[str, Any] = {"source": "folder", "folder": folder.name}
    if (folder / "metadata.json").is_file():
        metadata = {**read_json_object(folder / "metadata.json", FolderEpisodeError), **metadata}
    episode = Episode(
        frames={camera: _frames(folder / camera, num_frames) for camera in cameras},
        proprio=proprio.astype(np.float32),
        action=action.astype(np.float32),
        timestamps=timestamps,
        intrinsics={c: v["intrinsics"] for c, v in calibration.items() if "intrinsics" in v},
        extrinsics={c: v["extrinsics"] for c, v in calibration.items() if "extrinsics" in v},
        metadata=metadata,
    )
    try:
        return episode.validate()
    except ValueError as exc:
        raise FolderEpisodeError(f"{folder}: {exc}") from exc


def convert_folder(
    root: str,
    out: str,
    cameras: list[str] | None = None,
    fps: float = 10.0,
    episodes_per_shard: int = 10,
    strict: bool = False,
    overwrite: bool = False,
) -> str:
    """Convert a folder of episode folders (the plain layout of `cage.data.sources.folder`) into shards.

    Args:
        root: the folder holding one folder per episode.
        out: output folder of the shard set.
        cameras: the camera folders to convert (default: those of the first episode, which every episode
            must then have).
        fps: the recording rate: the manifest's, and the timestamps' where an episode has none.
        episodes_per_shard: episodes per tar file.
        strict: stop at the first episode that cannot be converted instead of dropping it.
        overwrite: replace an existing shard set in ``out``.

    Returns:
        Path of the manifest; ``conversion.json`` beside it lists every shard episode's folder and the
        dropped folders with their reasons.
    """
    root_path = Path(root).expanduser()
    if not root_path.is_dir():
        raise FileNotFoundError(f"{root_path}: no such folder (--root: one folder per episode)")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps=}")
    folders = sorted(p for p in root_path.iterdir() if p.is_dir() and (p / POSE_FILES[0]).exists())
    if not folders:
        raise ValueError(
            f"{root_path}: no episode folders (folders holding {POSE_FILES[0]}); see `cage data convert "
            "folder --help` for the layout"
        )
    if cameras is None:
        cameras = sorted(p.name for p in folders[0].iterdir() if p.is_dir() and _images(p))
        if not cameras:
            raise ValueError(f"{folders[0]}: no camera folder with {'/'.join(IMAGE_SUFFIXES)} frames")
    bad = [c for c in cameras if not CAMERA_NAME.match(c)]
    if bad:
        raise ValueError(f"camera names {bad} must match {CAMERA_NAME.pattern}")
    kept: list[str] = []
    dropped: list[dict[str, str]] = []

    def episodes() -> Iterator[Episode]:
        first: dict[str, dict[str, Any]] | None = None  # the first kept episode's camera layout
        for folder in progress_bar(folders, desc="converting episode folders", unit="episode"):
            try:
                episode = read_episode_folder(folder, cameras, fps)
                layout = camera_layout(episode)
                difference = layout_difference(layout, first)
                if difference:  # write_shards would refuse it, naming neither folder
                    raise FolderEpisodeError(
                        f"{folder}: cameras differ from the first kept episode's ({kept[0]}): {difference}; "
                        "every episode needs the same image sizes and cameras.json entries"
                    )
            except (FolderEpisodeError, OSError) as exc:
                if strict:
                    raise
                dropped.append({"folder": folder.name, "reason": str(exc)})
                continue
            first = first or layout
            kept.append(folder.name)
            yield episode

    manifest = write_converted(
        episodes(), out, fps, episodes_per_shard, overwrite, kept, dropped, "folder", root_path
    )
    report = {"source": "folder", "root": str(root_path.resolve()), "fps": fps, "cameras": list(cameras)}
    report["dropped"] = dropped
    report["episodes"] = [{"index": i, "folder": name} for i, name in enumerate(kept)]
    write_report(manifest, report, "folder", len(folders))
    return str(manifest)


def _images(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]


def _frames(folder: Path, num_frames: int) -> np.ndarray:
    """uint8 (T, H, W, 3) from ``folder/<index>.jpg|png``, indices 0 .. T-1."""
    if not folder.is_dir():
        raise FolderEpisodeError(f"{folder}: no such camera folder")
    by_index: dict[int, Path] = {}
    for path in _images(folder):
        if not (path.stem.isascii() and path.stem.isdigit()):  # "²".isdigit() too, which int() refuses
            raise FolderEpisodeError(f"{path}: frame files are named by their index (0.jpg, 000001.png, ...)")
        by_index[int(path.stem)] = path
    missing = sorted(set(range(num_frames)) - set(by_index))
    if missing or len(by_index) != num_frames:
        raise FolderEpisodeError(
            f"{folder}: {len(by_index)} frames for {num_frames} poses"
            + (f"; frame {missing[0]} missing" if missing else "")
        )
    return read_rgb_frames([by_index[t] for t in range(num_frames)], FolderEpisodeError)


def _array(path: Path, ndim: int) -> np.ndarray:
    if not path.is_file():
        raise FolderEpisodeError(f"{path}: missing")
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise FolderEpisodeError(f"{path}: not a numeric .npy array ({exc})") from exc
    if array.ndim != ndim or not np.issubdtype(array.dtype, np.number):
        raise FolderEpisodeError(
            f"{path}: expected a {ndim}-D numeric array, got {array.dtype} {array.shape}"
        )
    return array


def _cameras_json(path: Path, cameras: list[str]) -> dict[str, dict[str, Any]]:
    if not path.is_file():
        return {}
    calibration = read_json_object(path, FolderEpisodeError)
    unknown = sorted(set(calibration) - set(cameras))
    if unknown:
        raise FolderEpisodeError(f"{path}: cameras {unknown} are not converted (cameras: {cameras})")
    matrices: dict[str, dict[str, np.ndarray]] = {}
    for camera, entry in calibration.items():
        if not isinstance(entry, dict) or not set(entry) <= set(CALIBRATION_SHAPES):
            raise FolderEpisodeError(
                f"{path}: {camera!r} must hold 'intrinsics' (3x3) and/or 'extrinsics' (4x4)"
            )
        matrices[camera] = {}
        for kind, value in entry.items():
            try:
                matrix = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                matrix = None  # ragged rows or not numbers
            if matrix is None or matrix.shape != CALIBRATION_SHAPES[kind]:
                rows, cols = CALIBRATION_SHAPES[kind]
                raise FolderEpisodeError(f"{path}: {camera}.{kind} must be {rows} rows of {cols} numbers")
            matrices[camera][kind] = matrix
    return matrices
