"""RH20T demonstration folders, the layout the CAGE authors recorded in: ``cage data convert rh20t``.

::

    ROOT/task_0001_user_0010_scene_0001_cfg_0001/     one demo (also found one level down, RH20T_cfgN/)
      metadata.json                                     finish_time (ms), rating, bad_calib_view
      cam_<serial>/                                     one folder per camera
        color/<ts>.png | .jpg                           frames named by their 13-digit ms timestamp
        tcp/<ts>.npy                                    TCP pose (+ force/torque), per the cfg's robot
        gripper_info/<ts>.npy, gripper_command/<ts>.npy [0]: the encoded width, per the cfg's gripper
        depth/<ts>.png                                  optional uint16 (mm; L515 "cam_f...": 0.25 mm)
        timestamps.npy                                  optional; RH20T's is a pickled dict (not read)

What the official CAGE preprocessing keeps is kept: demos with ``rating > 1`` and ``finish_time != -1``,
cut to the cameras' common time window (their second to second-to-last frame, +-50 ms, and at most
``finish_time`` + 50 ms), 1 to 120 s long. Camera roles come from each cfg's table (`RH20T_CONFIGS`: the
in-hand camera and the front camera CAGE trains with), or ``cameras``. The fixed camera's frames set
the time steps; the in-hand frame nearest each one in time joins it, and a step with none within the
tolerance is dropped and counted. Poses become xyz + rot6d in metres in RH20T's aligned base frame (the
robots' conventions undone as the official code does), widths metres. RH20T records no commanded pose:
the action at a step is the TCP measured at the next one (the official loader's future poses), with the
gripper command recorded there. ``timestamps.npy`` is read only when it holds plain numbers
(``allow_pickle=False``); RH20T's pickled dict is not, so the timestamps come from the frame file names
and the demo is flagged. RH20T's calibration files (``calib/<ts>/intrinsics.npy``, ...) are pickled dicts
too, not read: ``depth`` is stored without the intrinsics point-cloud policies (RISE-lite) need, so they
cannot use it (readers leave such depth out, and refuse it when asked for). A demo whose cameras
differ from the first kept demo's (image sizes without ``resize``) is dropped. Every drop has its reason,
in the terminal and in ``conversion.json``; a worker process that dies is an error naming its demos.
"""

from __future__ import annotations

import collections
import multiprocessing
import re
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from cage.data.episode import Episode
from cage.data.shards import camera_layout, layout_difference
from cage.data.sources.files import IMAGE_SUFFIXES, read_rgb_frames
from cage.data.sources.poses import rotation_matrices
from cage.data.sources.report import write_converted, write_report
from cage.utils import progress_bar, read_json_object

DEMO_NAME = re.compile(r"^task_(\d+)_user_(\d+)_scene_(\d+)_cfg_(\d+)$")
MIN_LENGTH_MS, MAX_LENGTH_MS, WINDOW_SLACK_MS = 1_000, 120_000, 50
_A_TCP = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # UR5's TCP alignment (RH20T API)


@dataclass(frozen=True)
class RH20TConfig:
    """One RH20T platform configuration: how its TCP and gripper values read, and its cameras."""

    robot: str
    tcp: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # raw (T, k) -> xyz (T, 3) m, R (T, 3, 3)
    width: Callable[[np.ndarray], np.ndarray]  # encoded gripper value -> metres
    in_hand: str
    fixed: str


def _flexiv(tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # xyz m + quaternion w first
    return tcp[:, :3], rotation_matrices(tcp[:, 3:7], "quat_wxyz")


def _ur5(tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # xyz m + rotation vector; base x, y flipped
    flip = np.diag([-1.0, -1.0, 1.0])
    return tcp[:, :3] * [-1.0, -1.0, 1.0], flip @ rotation_matrices(tcp[:, 3:6], "axis_angle") @ _A_TCP


def _franka(tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # xyz m + rotation vector
    return tcp[:, :3], rotation_matrices(tcp[:, 3:6], "axis_angle") @ np.diag([-1.0, 1.0, -1.0])


def _kuka(tcp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # xyz mm + static-axes xyz Euler angles, rad
    return tcp[:, :3] / 1000.0, rotation_matrices(tcp[:, 3:6], "euler", "xyz")


def _dahuan(w: np.ndarray) -> np.ndarray:  # AG-95: 0..1000 is 0..95 mm
    return w / 1000.0 * 0.095


def _robotiq(w: np.ndarray) -> np.ndarray:  # 2F-85: 0 is open (85 mm), 255 closed
    return (255.0 - w) / 255.0 * 0.085


# The official CAGE code's tables (tcp_to_xyz_rot, decode_gripper_width, its front cameras) and the RH20T
# API's configs.json. cfg 3's WSG-50 reads as centimetres there; the API divides by 1.1 instead: check a
# converted set's widths (`cage data inspect`) before training on cfg 3.
RH20T_CONFIGS = {
    1: RH20TConfig("flexiv", _flexiv, _dahuan, "043322070878", "750612070851"),
    2: RH20TConfig("flexiv", _flexiv, _dahuan, "104422070042", "f0461559"),
    3: RH20TConfig("ur5", _ur5, lambda w: w / 100.0, "045322071843", "f0172289"),
    4: RH20TConfig("ur5", _ur5, _robotiq, "045322071843", "f0172289"),
    5: RH20TConfig("franka", _franka, lambda w: w / 100_000.0, "104422070042", "f0461559"),
    6: RH20TConfig("kuka", _kuka, _robotiq, "135122075425", "f0271510"),
    7: RH20TConfig("kuka", _kuka, _robotiq, "135122075425", "f0271510"),
}


class RH20TDemoError(ValueError):
    """One demo that is not converted; the message names the file or the rule."""


def convert_rh20t(
    root: str,
    out: str,
    cameras: str | None = None,
    tolerance_ms: float = 50.0,
    depth: bool = False,
    resize: int | None = None,
    fps: float = 10.0,
    workers: int = 1,
    episodes_per_shard: int = 10,
    strict: bool = False,
    overwrite: bool = False,
) -> str:
    """Convert RH20T / CAGE demo folders into a cage shard set.

    Args:
        root: a folder holding ``task_*_user_*_scene_*_cfg_*`` demos (or ``RH20T_cfgN/`` folders of them).
        out: output folder of the shard set.
        cameras: ``fixed=SERIAL,in_hand=SERIAL`` (``cam_`` prefix optional) instead of the cfg's tables.
        tolerance_ms: how far in time an in-hand frame may be from the fixed frame it joins.
        depth: also convert the fixed camera's depth (millimetres), stored without intrinsics: RH20T's
            calibration files are pickles, which are not read, so point-cloud policies (RISE-lite) cannot
            use it; readers skip it by default.
        resize: the frames' shorter side after conversion (default: as recorded).
        fps: the manifest's frame rate (RH20T records about 10 Hz per camera).
        workers: demos read in parallel processes.
        episodes_per_shard: episodes per tar file.
        strict: stop at the first demo that is not converted instead of dropping it.
        overwrite: replace an existing shard set in ``out``.

    Returns:
        Path of the manifest; ``conversion.json`` beside it lists every shard episode's demo, its frame
        counts and the frames alignment dropped, and the dropped demos with their reasons.
    """
    root_path = Path(root).expanduser()
    if not root_path.is_dir():
        raise FileNotFoundError(f"{root_path}: no such folder (--root: RH20T demo folders)")
    demos = sorted(
        (
            p
            for p in [*root_path.iterdir(), *root_path.glob("RH20T_cfg*/*")]
            if p.is_dir() and DEMO_NAME.match(p.name)
        ),
        key=lambda p: p.name,
    )
    if not demos:
        raise ValueError(
            f"{root_path}: no task_XXXX_user_XXXX_scene_XXXX_cfg_XXXX demo folders (is it RH20T-shaped?)"
        )
    roles = parse_roles(cameras) if cameras else None
    if tolerance_ms <= 0 or workers < 1:
        raise ValueError(f"need tolerance_ms > 0 and workers >= 1, got {tolerance_ms=} {workers=}")
    kept: list[dict[str, Any]] = []
    dropped: list[dict[str, str]] = []
    if depth:
        warnings.warn(
            "rh20t: the depth is stored without intrinsics (RH20T's calibration files are pickles, which are "
            "not read), so point-cloud policies (RISE-lite) cannot use it",
            stacklevel=2,
        )
    jobs = [(demo, roles, tolerance_ms, depth, resize) for demo in demos]

    def episodes() -> Iterator[Episode]:
        names = [demo.name for demo in demos]
        results = _in_workers(_convert_one, jobs, names, workers) if workers > 1 else map(_convert_one, jobs)
        first: dict[str, dict[str, Any]] | None = None  # the first kept demo's camera layout
        for demo, (episode, reason) in zip(
            demos,
            progress_bar(results, total=len(demos), desc="converting rh20t demos", unit="demo"),
            strict=True,
        ):
            if episode is not None:
                layout = camera_layout(episode)
                difference = layout_difference(layout, first)
                if difference:  # write_shards would refuse it, naming neither demo
                    first_demo, episode = kept[0]["demo"], None
                    reason = f"{demo}: cameras differ from the first kept demo's ({first_demo}): {difference}"
                    reason += "; every demo needs the same (--resize: one shorter side for all)"
            if episode is None:
                if strict:
                    raise RH20TDemoError(reason)
                dropped.append({"demo": demo.name, "reason": reason})
                continue
            first = first or layout
            kept.append({"index": len(kept), "demo": demo.name, **episode.metadata["conversion"]})
            yield episode

    manifest = write_converted(
        episodes(), out, fps, episodes_per_shard, overwrite, kept, dropped, "demo", root_path
    )
    report = {
        "source": "rh20t",
        "root": str(root_path.resolve()),
        "tolerance_ms": tolerance_ms,
        "cameras": cameras,
    }
    report.update(dropped=dropped, episodes=kept)
    write_report(manifest, report, "demo", len(demos))
    return str(manifest)


def parse_roles(cameras: str) -> dict[str, str]:
    """``"fixed=750612070851,in_hand=cam_043322070878"`` -> {"fixed": "750612070851", "in_hand": ...}."""
    roles = {}
    for pair in cameras.split(","):
        name, _, serial = (part.strip() for part in pair.partition("="))
        roles[name] = serial.removeprefix("cam_")
    if sorted(roles) != ["fixed", "in_hand"] or not all(roles.values()):
        raise ValueError(f"cameras: expected fixed=SERIAL,in_hand=SERIAL, got {cameras!r}")
    return roles


def read_demo(
    demo: Path, roles: Mapping[str, str] | None, tolerance_ms: float, depth: bool, resize: int | None
) -> Episode:
    """One RH20T demo as a validated `Episode` (see the module docstring); `RH20TDemoError` otherwise."""
    config_id = int(DEMO_NAME.match(demo.name).group(4))
    config = RH20T_CONFIGS.get(config_id)
    if config is None:
        raise RH20TDemoError(f"{demo}: cfg {config_id} is not one of RH20T's {sorted(RH20T_CONFIGS)}")
    metadata = read_json_object(demo / "metadata.json", RH20TDemoError)
    finish, rating = metadata.get("finish_time", -1), metadata.get("rating", 0)
    if finish == -1 or rating <= 1:
        raise RH20TDemoError(
            f"{demo / 'metadata.json'}: rating {rating}, finish_time {finish} (kept: rating > 1, finished)"
        )
    roles = dict(roles or {"fixed": config.fixed, "in_hand": config.in_hand})
    bad = {str(s).removeprefix("cam_") for s in metadata.get("bad_calib_view") or []}
    folders = {}
    for role, serial in roles.items():
        folders[role] = demo / f"cam_{serial}"
        if not (folders[role] / "color").is_dir():
            raise RH20TDemoError(f"{folders[role]}: the {role} camera's folder (or its color/) is missing")
        if serial in bad:
            raise RH20TDemoError(f"{demo / 'metadata.json'}: the {role} camera {serial} is in bad_calib_view")
    stamps, flagged = {}, []
    for role, folder in folders.items():
        stamps[role], from_names = _timestamps(folder)
        if from_names:
            flagged.append(role)
    start = max(int(ts[1]) for ts in stamps.values()) - WINDOW_SLACK_MS
    end = min(min(int(ts[-2]) for ts in stamps.values()) + WINDOW_SLACK_MS, int(finish) + WINDOW_SLACK_MS)
    if not MIN_LENGTH_MS <= end - start <= MAX_LENGTH_MS:
        raise RH20TDemoError(
            f"{demo}: {(end - start) / 1000:.1f} s in the cameras' common window (kept: 1-120 s)"
        )
    fixed = stamps["fixed"][(stamps["fixed"] >= start) & (stamps["fixed"] <= end)]
    in_hand = stamps["in_hand"]
    nearest = np.abs(in_hand[None, :] - fixed[:, None]).argmin(axis=1)
    aligned = np.abs(in_hand[nearest] - fixed) <= tolerance_ms
    fixed, nearest = fixed[aligned], nearest[aligned]
    too_few = (
        f"{demo}: fewer than 2 time steps with a fixed frame, an in-hand frame within {tolerance_ms:g} ms"
    )
    if len(fixed) < 2:
        raise RH20TDemoError(too_few)
    tcp_size = 7 if config.robot == "flexiv" else 6
    raw = {
        name: _stack([folders["fixed"] / name / f"{ts}.npy" for ts in fixed], size)
        for name, size in (("tcp", tcp_size), ("gripper_info", 1), ("gripper_command", 1))
    }
    valid = np.isfinite(raw["tcp"][:, :tcp_size]).all(axis=1) & np.any(raw["tcp"][:, :tcp_size] != 0, axis=1)
    if valid.sum() < 2:
        raise RH20TDemoError(f"{too_few} and a valid TCP")
    fixed, nearest = fixed[valid], nearest[valid]
    xyz, rotation = config.tcp(raw["tcp"][valid, :tcp_size].astype(np.float64))
    pose = np.concatenate([xyz, rotation[:, :2, :].reshape(-1, 6)], axis=1)
    measured, commanded = (
        config.width(raw[name][valid, 0].astype(np.float64)) for name in ("gripper_info", "gripper_command")
    )
    following = np.minimum(np.arange(len(fixed)) + 1, len(fixed) - 1)  # the last step's action repeats it
    frames = {
        "fixed": _images([folders["fixed"] / "color" / str(ts) for ts in fixed], resize),
        "in_hand": _images([folders["in_hand"] / "color" / str(in_hand[i]) for i in nearest], resize),
    }
    depth_frames = {}
    if depth:
        scale = 0.25 if roles["fixed"].startswith("f") else 1.0  # L515 records 0.25 mm units
        depth_frames["fixed"] = np.stack(
            [_depth(folders["fixed"] / "depth" / f"{ts}.png", scale) for ts in fixed]
        )
    episode = Episode(
        frames=frames,
        depth=depth_frames,
        proprio=np.concatenate([pose, measured[:, None]], axis=1).astype(np.float32),
        action=np.concatenate([pose[following], commanded[following, None]], axis=1).astype(np.float32),
        timestamps=(fixed - fixed[0]) / 1000.0,
        metadata={
            "source": "rh20t", "demo": demo.name, "cfg": config_id, "robot": config.robot,
            "cameras": {role: f"cam_{serial}" for role, serial in roles.items()},
            "rating": rating, "finish_time": finish,
            "conversion": {
                "frames": len(fixed), "dropped_unaligned": int((~aligned).sum()),
                "dropped_invalid_tcp": int((~valid).sum()), "timestamps_from_file_names": flagged,
            },
        },
    )  # fmt: skip
    try:
        return episode.validate()
    except ValueError as exc:
        raise RH20TDemoError(f"{demo}: {exc}") from exc


def _convert_one(job: tuple) -> tuple[Episode | None, str | None]:
    try:
        return read_demo(*job), None
    except (RH20TDemoError, OSError) as exc:
        return None, str(exc)


def _in_workers(function: Callable, jobs: Iterable, names: list[str], workers: int) -> Iterator:
    """``function(job)`` for each job, in order, from ``workers`` spawned processes, one job each at a time
    (a full-resolution demo takes several GB). A worker that dies (the out-of-memory killer's SIGKILL) is
    one `ChildProcessError` naming the demos it may have held: `multiprocessing.Pool` would wait forever."""
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    pending: collections.deque = collections.deque()  # (name, future), in job order
    try:
        for name, job in zip(names, jobs, strict=True):
            pending.append((name, pool.submit(function, job)))
            if len(pending) == workers:
                yield _next_result(pending)
        while pending:
            yield _next_result(pending)
    finally:  # nothing new starts; demos still in flight (an error, or strict) finish and their workers exit
        pool.shutdown(wait=False, cancel_futures=True)


def _next_result(pending: collections.deque) -> Any:
    name, future = pending.popleft()
    try:
        return future.result()
    except BrokenProcessPool as exc:  # every job in flight then fails: the dead worker held one of them
        others = [n for n, f in pending if isinstance(f.exception(), BrokenProcessPool)]
        held = f"it{' or ' + ', '.join(others) if others else ''}"
        raise ChildProcessError(
            f"demo {name}: a worker process died converting {held} (killed, most likely out of memory: a "
            "full-resolution demo takes several GB); try fewer --workers (or --resize)"
        ) from exc


def _timestamps(folder: Path) -> tuple[np.ndarray, bool]:
    """The color frames' ms timestamps, sorted, and whether they came from the file names."""
    path = folder / "timestamps.npy"
    if path.is_file():
        try:
            values = np.load(path, allow_pickle=False)  # RH20T's pickled dict raises here, by design
            if values.ndim == 1 and np.issubdtype(values.dtype, np.number) and len(values) >= 3:
                return np.sort(values.astype(np.int64)), False
        except ValueError:
            pass
    names = [p.stem for p in (folder / "color").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
    if not all(n.isdigit() for n in names) or len(names) < 3:
        raise RH20TDemoError(f"{folder / 'color'}: needs at least 3 frames named by their ms timestamp")
    return np.sort(np.array([int(n) for n in names], dtype=np.int64)), True


def _images(stems: list[Path], resize: int | None) -> np.ndarray:
    """The frames ``<stem>.png`` (or .jpg: RH20T's extraction script writes those)."""
    paths = []
    for stem in stems:
        path = next((stem.with_suffix(s) for s in IMAGE_SUFFIXES if stem.with_suffix(s).is_file()), None)
        if path is None:
            raise RH20TDemoError(f"{stem}.png: missing")
        paths.append(path)
    return read_rgb_frames(paths, RH20TDemoError, resize)


def _depth(path: Path, scale: float) -> np.ndarray:
    try:
        with Image.open(path) as image:
            values = np.asarray(image).astype(np.float64) * scale
    except OSError as exc:  # a missing file too
        raise RH20TDemoError(f"{path}: cannot read the depth frame ({exc})") from exc
    return np.round(values).astype(np.uint16)


def _stack(paths: list[Path], size: int) -> np.ndarray:
    """(T, k) from one vector file per time step, all of one length k >= ``size``."""
    vectors = [_vector(path) for path in paths]
    lengths = sorted({len(v) for v in vectors})
    if len(lengths) > 1 or lengths[0] < size:
        raise RH20TDemoError(
            f"{paths[0].parent}: vectors of {lengths} values; the cfg's robot needs {size} in every file"
        )
    return np.stack(vectors)


def _vector(path: Path) -> np.ndarray:
    try:
        value = np.load(path, allow_pickle=False)
    except FileNotFoundError as exc:
        raise RH20TDemoError(f"{path}: missing") from exc
    except (OSError, ValueError) as exc:
        raise RH20TDemoError(f"{path}: not a numeric .npy array ({exc})") from exc
    value = np.asarray(value).reshape(-1)
    if value.size == 0 or not np.issubdtype(value.dtype, np.number):
        raise RH20TDemoError(f"{path}: expected a numeric vector, got {value.dtype} {value.shape}")
    return value.astype(np.float64)
