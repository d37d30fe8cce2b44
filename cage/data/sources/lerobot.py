"""LeRobot dataset folders (codebase v2.1 and v3.0) as cage episodes: ``cage data convert lerobot``.

What is read, laid out as lerobot's ``datasets/utils.py`` and its v2.1 -> v3.0 converter write it:
``meta/info.json`` (codebase_version, fps, features, the data_path / video_path templates, chunks_size);
v2.1 (v2.0 alike): ``meta/episodes.jsonl``, ``meta/tasks.jsonl``, one parquet file per episode and one
mp4 per camera and episode in chunk ``episode_index // chunks_size``; v3.0:
``meta/episodes/chunk-*/file-*.parquet`` (one row per episode: ``data/{chunk,file}_index``,
``videos/<key>/{chunk_index,file_index,from_timestamp}``), ``meta/tasks.parquet``, and data and video
files holding several episodes each, an episode's video starting at its ``from_timestamp``.

Frame i of an episode is the video frame whose presentation time is nearest ``from_timestamp +
timestamp[i]`` (lerobot's own rule) and must lie within half a frame period of it. Proprio and action
become cage's 10-D poses through a `cage.data.sources.poses.PoseMapping` each. An episode that cannot
be converted (a missing file, NaN, a video shorter than its rows, another video size than the first
kept episode's) is dropped with its reason, printed and kept in ``conversion.json`` beside the manifest;
what concerns the whole dataset (an unknown camera key, joint-space features, a mapping that does not
fit) is one error naming info.json and the field.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from cage.data.episode import CAMERA_NAME, Episode
from cage.data.shards import camera_layout, layout_difference
from cage.data.sources.poses import PoseMapping
from cage.data.sources.report import write_converted, write_report
from cage.data.sources.video import decode_frames, require_av
from cage.utils import progress_bar

V2_VERSIONS, V3_VERSIONS = ("v2.0", "v2.1"), ("v3.0",)
DEFAULT_PATHS = {  # (data_path, video_path) where info.json has none
    "v2": ("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
           "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"),
    "v3": ("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
           "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"),
}  # fmt: skip


class LeRobotEpisodeError(ValueError):
    """One episode that cannot be converted; the message names the file and the episode."""


def parse_cameras(cameras: str | Mapping[str, str]) -> dict[str, str]:
    """``"fixed=observation.images.top,in_hand=observation.images.wrist"`` (or a dict) -> {camera: key}."""
    if isinstance(cameras, str):
        pairs = [[part.strip() for part in pair.split("=", 1)] for pair in cameras.split(",") if pair.strip()]
        bad = [pair for pair in pairs if len(pair) != 2 or not all(pair)]
        if bad or len({name for name, *_ in pairs}) != len(pairs):
            raise ValueError(
                f"cameras: expected distinct NAME=VIDEO_KEY pairs separated by commas, got {cameras!r}"
            )
        cameras = dict(pairs)
    mapping = {str(name): str(key) for name, key in dict(cameras).items()}
    if not mapping or not all(CAMERA_NAME.match(name) for name in mapping):
        raise ValueError(
            f"cameras: needs NAME=VIDEO_KEY pairs, names matching {CAMERA_NAME.pattern}; got {mapping}"
        )
    return mapping


class LeRobotSource:
    """A LeRobot dataset folder, read as cage episodes (arguments: see `convert_lerobot`).

    Raises:
        ValueError, FileNotFoundError: for the dataset as a whole, naming the file and the field.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        cameras: str | Mapping[str, str],
        state: PoseMapping | Mapping[str, Any],
        action: PoseMapping | Mapping[str, Any] | None = None,
        state_key: str = "observation.state",
        action_key: str = "action",
    ) -> None:
        require_av()  # before anything is read: without PyAV no episode converts
        self.root = Path(root).expanduser()
        self.info_path = self.root / "meta" / "info.json"
        self.info = _read_json(self.info_path)
        self.version = self.info.get("codebase_version")
        if self.version not in V2_VERSIONS + V3_VERSIONS:
            raise ValueError(f"{self.info_path}: codebase_version {self.version!r} is not v2.0, v2.1 or v3.0")
        self.v3 = self.version in V3_VERSIONS
        self.fps = float(self.info.get("fps") or 0)
        features = self.info.get("features")
        if self.fps <= 0 or not isinstance(features, dict):
            raise ValueError(f"{self.info_path}: needs fps > 0 (got {self.info.get('fps')!r}) and features")
        self.cameras = parse_cameras(cameras)
        videos = sorted(key for key, feature in features.items() if feature.get("dtype") == "video")
        for name, key in self.cameras.items():
            if key not in videos:
                raise ValueError(
                    f"{self.info_path}: camera {name!r} maps to {key!r}, which is not a video feature; "
                    f"video features: {', '.join(videos) or 'none'}"
                )
        self.state_key, self.action_key = state_key, action_key
        action = state if action is None else action
        self.state, self.action = (
            m if isinstance(m, PoseMapping) else PoseMapping(**m) for m in (state, action)
        )
        for key, mapping in ((state_key, self.state), (action_key, self.action)):
            if key not in features:
                raise ValueError(f"{self.info_path}: no feature {key!r}; features: {', '.join(features)}")
            mapping.check(key, features[key], self.info_path)
        self.dims = {key: int(features[key]["shape"][0]) for key in (state_key, action_key)}
        default_data, default_video = DEFAULT_PATHS["v3" if self.v3 else "v2"]
        self.data_template = self.info.get("data_path") or default_data
        self.video_template = self.info.get("video_path") or default_video
        self.chunks_size = int(self.info.get("chunks_size") or 1000)
        self.episodes_path, self.meta = self._load_episodes()
        self.tasks = self._load_tasks()
        try:  # a template of another version fails here, once, rather than in every episode
            first = next(iter(self.meta))
            self._data_file(first)
            for key in self.cameras.values():
                self._video(first, key)
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise ValueError(
                f"{self.info_path}: data_path or video_path do not fit {self.version} ({exc})"
            ) from exc
        self._table: tuple[Path | None, Any] = (None, None)
        self.kept: list[int] = []
        self.dropped: list[dict[str, Any]] = []

    def select(self, indices: list[int] | None = None) -> list[int]:
        """The episode indices to convert (None: all), checked against the episodes metadata."""
        missing = sorted(set(indices or []) - set(self.meta))
        if missing:
            raise ValueError(
                f"{self.episodes_path}: no episodes {missing}; it lists {len(self.meta)} episodes"
            )
        return list(self.meta) if indices is None else sorted(set(indices))

    def episodes(self, indices: list[int] | None = None, strict: bool = False) -> Iterator[Episode]:
        """The convertible episodes in index order; the others go to ``self.dropped`` (raised if strict)."""
        selected = self.select(indices)
        self.kept.clear()  # in place: a caller may hold these lists while the stream runs
        self.dropped.clear()
        bar = progress_bar(total=len(selected), desc="converting lerobot episodes", unit="episode")
        first: dict[str, dict[str, Any]] | None = None  # the first kept episode's camera layout
        try:
            for index in selected:
                try:
                    episode = self.episode(index)
                    layout = camera_layout(episode)
                    difference = layout_difference(layout, first)
                    if difference:  # write_shards would refuse it, naming neither episode
                        raise LeRobotEpisodeError(
                            f"{self.root} episode {index}: cameras differ from the first kept episode's "
                            f"(episode {self.kept[0]}): {difference}; every episode needs the same video size"
                        )
                except (ValueError, OSError, require_av().error.FFmpegError) as exc:
                    if strict:
                        raise
                    self.dropped.append({"episode_index": index, "reason": str(exc)})
                    bar.set_postfix(dropped=len(self.dropped))
                else:
                    first = first or layout
                    self.kept.append(index)
                    yield episode
                bar.update(1)
        finally:
            bar.close()

    def episode(self, index: int) -> Episode:
        """Episode ``index``, validated; `LeRobotEpisodeError` or FileNotFoundError name the file."""
        timestamps, state, action, task = self._rows(index)
        frames = {}
        for name, key in self.cameras.items():
            path, start = self._video(index, key)
            frames[name] = decode_frames(path, start + timestamps, self.fps, f"episode {index}, {key}")
        tasks = self.meta[index].get("tasks") or []
        tasks = [tasks] if isinstance(tasks, str) else [str(t) for t in tasks]
        metadata = {"source": "lerobot", "dataset": self.root.name, "codebase_version": self.version}
        metadata.update(robot_type=self.info.get("robot_type"), episode_index=index, tasks=tasks)
        metadata["task"] = self.tasks.get(task, tasks[0] if tasks else None)
        proprio, action = self.state.to_pose10(state), self.action.to_pose10(action)
        try:
            return Episode(frames, proprio, action, timestamps, metadata=metadata).validate()
        except ValueError as exc:
            raise LeRobotEpisodeError(f"{self.root} episode {index}: {exc}") from exc

    def _load_episodes(self) -> tuple[Path, dict[int, dict[str, Any]]]:
        import pyarrow.parquet as pq

        if not self.v3:
            path = self.root / "meta" / "episodes.jsonl"
            rows = _read_json(path, lines=True)
        else:
            path = self.root / "meta" / "episodes"
            files, rows = sorted(path.glob("chunk-*/file-*.parquet")), []
            if not files:
                raise FileNotFoundError(f"{path}: no chunk-*/file-*.parquet (a v3.0 dataset's episodes)")
            required = ["episode_index", "data/chunk_index", "data/file_index"]
            required += [
                f"videos/{k}/{f}" for k in self.cameras.values() for f in ("chunk_index", "file_index")
            ]
            required += [f"videos/{k}/from_timestamp" for k in self.cameras.values()]
            for file in files:
                names = pq.ParquetFile(file).schema_arrow.names
                missing = [column for column in required if column not in names]
                if missing:
                    raise ValueError(f"{file}: no column {missing[0]!r} (v3.0 episodes metadata)")
                columns = [n for n in names if not n.startswith("stats/")]  # per-episode stats: not needed
                rows += pq.read_table(file, columns=columns).to_pylist()
        if not rows or any("episode_index" not in row for row in rows):
            raise ValueError(f"{path}: no episodes, or an entry without 'episode_index'")
        return path, dict(sorted((int(row["episode_index"]), row) for row in rows))

    def _load_tasks(self) -> dict[int, str]:
        """task_index -> task; only for the metadata, so a missing file means no task names."""
        import pyarrow.parquet as pq

        path = self.root / "meta" / ("tasks.parquet" if self.v3 else "tasks.jsonl")
        if not path.is_file():
            return {}
        if not self.v3:
            return {int(row["task_index"]): str(row["task"]) for row in _read_json(path, lines=True)}
        table = pq.read_table(path)
        # lerobot writes the task strings as the pandas index: "__index_level_0__", or "task" when named.
        text = next((n for n in ("task", "__index_level_0__") if n in table.column_names), None)
        if "task_index" not in table.column_names or text is None:
            raise ValueError(
                f"{path}: expected a 'task_index' column and the task strings ('task' or the index)"
            )
        return {
            int(i): str(t)
            for i, t in zip(table["task_index"].to_pylist(), table[text].to_pylist(), strict=True)
        }

    def _data_file(self, index: int) -> Path:
        meta = self.meta[index]
        if self.v3:
            return self.root / self.data_template.format(
                chunk_index=int(meta["data/chunk_index"]), file_index=int(meta["data/file_index"])
            )
        return self.root / self.data_template.format(
            episode_chunk=index // self.chunks_size, episode_index=index
        )

    def _video(self, index: int, key: str) -> tuple[Path, float]:
        """The camera's video file and the time (s) the episode starts at in it."""
        meta, prefix = self.meta[index], f"videos/{key}/"
        if not self.v3:
            chunk = index // self.chunks_size
            path = self.video_template.format(episode_chunk=chunk, episode_index=index, video_key=key)
            return self.root / path, 0.0
        path = self.video_template.format(
            video_key=key,
            chunk_index=int(meta[prefix + "chunk_index"]),
            file_index=int(meta[prefix + "file_index"]),
        )
        return self.root / path, float(meta[prefix + "from_timestamp"])

    def _rows(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int | None]:
        """Timestamps (T,), state (T, D), action (T, D') and the first task_index of episode ``index``."""
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        path = self._data_file(index)
        where = f"{path} (episode {index})"
        if self._table[0] != path:  # a v3.0 file holds consecutive episodes: read it once
            if not path.is_file():
                raise FileNotFoundError(f"{path}: no such data file (episode {index})")
            names = pq.ParquetFile(path).schema_arrow.names
            needed = ["timestamp", "episode_index", self.state_key, self.action_key]
            missing = [column for column in needed if column not in names]
            if missing:
                raise LeRobotEpisodeError(f"{where}: no column {missing[0]!r}")
            wanted = [c for c in dict.fromkeys([*needed, "frame_index", "task_index"]) if c in names]
            self._table = (path, pq.read_table(path, columns=wanted))
        table = self._table[1].filter(pc.equal(self._table[1]["episode_index"], index))
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        length = self.meta[index].get("length")
        if table.num_rows == 0 or (length is not None and int(length) != table.num_rows):
            raise LeRobotEpisodeError(
                f"{where}: {table.num_rows} rows, the episodes metadata says length {length}"
            )
        timestamps = _column(table, "timestamp", where, 1)[:, 0]
        state = _column(table, self.state_key, where, self.dims[self.state_key])
        action = _column(table, self.action_key, where, self.dims[self.action_key])
        task = table["task_index"][0].as_py() if "task_index" in table.column_names else None
        return timestamps, state, action, task


def convert_lerobot(
    root: str,
    out: str,
    cameras: str | dict[str, str],
    state: PoseMapping,
    action: PoseMapping | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    episodes: list[int] | None = None,
    episodes_per_shard: int = 10,
    strict: bool = False,
    overwrite: bool = False,
) -> str:
    """Convert a LeRobot dataset folder (codebase v2.1 or v3.0) into a cage shard set.

    Args:
        root: the LeRobot dataset folder (holding meta/info.json).
        out: output folder of the shard set.
        cameras: cage camera name -> LeRobot video key, e.g.
            ``fixed=observation.images.top,in_hand=observation.images.wrist``.
        state: where the end-effector pose and gripper width sit in ``state_key`` (becomes proprio).
        action: the same for ``action_key``; default: laid out as ``state``.
        state_key: LeRobot feature of the measured pose.
        action_key: LeRobot feature of the commanded pose.
        episodes: LeRobot episode indices to convert (default: all).
        episodes_per_shard: episodes per tar file.
        strict: stop at the first episode that cannot be converted instead of dropping it.
        overwrite: replace an existing shard set in ``out``.

    Returns:
        Path of the manifest. Dropped episodes and their reasons are printed and written, with the
        mapping and the LeRobot index of every shard episode, to ``conversion.json`` beside it.
    """
    source = LeRobotSource(root, cameras, state, action, state_key, action_key)
    selected = source.select(episodes)
    stream = source.episodes(selected, strict)
    manifest = write_converted(
        stream, out, source.fps, episodes_per_shard, overwrite, source.kept, source.dropped, "episode_index",
        source.root,
    )  # fmt: skip
    report = {"source": "lerobot", "root": str(source.root.resolve()), "codebase_version": source.version}
    report.update(fps=source.fps, cameras=source.cameras, state_key=state_key, state=asdict(source.state))
    report.update(action_key=action_key, action=asdict(source.action), dropped=source.dropped)
    report["episodes"] = [{"index": i, "episode_index": e} for i, e in enumerate(source.kept)]
    write_report(manifest, report, "episode_index", len(selected))
    return str(manifest)


def _column(table: Any, name: str, where: str, dim: int) -> np.ndarray:
    """A numeric (list) column as float64 (rows, dim), refusing missing and non-finite values."""
    import pyarrow as pa

    column = table[name].combine_chunks()
    lists = (pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list)
    if not column.null_count and any(is_list(column.type) for is_list in lists):
        column = column.flatten()  # flatten, not .values: it respects a sliced array's offset
    if column.null_count:
        raise LeRobotEpisodeError(f"{where}: column {name!r} has missing values")
    values = np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
    if values.size != table.num_rows * dim:
        raise LeRobotEpisodeError(f"{where}: column {name!r} does not hold {dim} values in every row")
    values = values.reshape(table.num_rows, dim)
    bad = np.argwhere(~np.isfinite(values))
    if len(bad):
        raise LeRobotEpisodeError(f"{where}: column {name!r} has NaN or inf (first at frame {bad[0][0]})")
    return values


def _read_json(path: Path, lines: bool = False) -> Any:
    """A JSON (or, with ``lines``, JSON lines) metadata file; errors name it."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (is {path.parent.parent} a LeRobot dataset?)")
    try:
        text = path.read_text()
        return [json.loads(line) for line in text.splitlines() if line.strip()] if lines else json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from exc
