"""Evaluation positions: the initial object poses of every trial, generated beforehand.

Following the paper (Appendix, "Evaluation Details") and the official ``eval_positions.py``, the
positions are drawn once per task from a seed, so every policy and every level is evaluated on the
same layouts:

1. per object, its region is split into about ``sqrt(N * aspect)`` x ``N / that`` grid cells, one
   uniform point is drawn in each cell, and the points are shuffled and cut to N (stratified: the
   layouts cover the region evenly instead of clumping, which matters with only 15 trials);
2. the objects are paired trial by trial without overlap: a partner is drawn among the remaining
   points whose clearance (centre distance minus both clearance radii) is positive, with probability
   proportional to clearance + a bias; a dead end restarts the draw, up to a retry budget;
3. each object gets a uniform yaw over its ``yaw_range`` when the spec has that field (as
   ``cage.sim.TaskSpec`` does; an object it leaves out, a round one, keeps yaw 0), else over the
   full circle.

The result is a JSON document (``positions.json`` next to the results); one trial's entry is exactly
what ``TabletopEnv.reset(init=...)`` takes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

FORMAT_VERSION = 1


class TaskLayout(Protocol):
    """What the positions need of a task (``cage.sim.TaskSpec`` provides it)."""

    name: str
    objects: Sequence[str]
    regions: Mapping[str, tuple[float, float, float, float]]
    object_radius: Mapping[str, float]


def generate_positions(
    spec: TaskLayout,
    n: int,
    seed: int = 0,
    max_retries: int = 1000,
    clearance_bias: float = 0.05,
) -> list[dict[str, Any]]:
    """Initial object poses for ``n`` trials; deterministic in (spec, n, seed).

    Args:
        spec: the task's randomized objects, their regions (x_min, x_max, y_min, y_max) in metres in
            the robot base frame, and clearance radii in metres.
        n: number of trials.
        seed: seed of the draw.
        max_retries: how many times the pairing may restart after a dead end.
        clearance_bias: metres added to every clearance before it becomes a pairing probability, so
            that tight (but valid) pairs are still drawn. The official code adds 0.1 in a normalized
            top-down frame about 0.5-0.7 m across.

    Returns:
        One ``{"objects": {name: {"xy": [x, y], "yaw": rad}}}`` per trial.

    Raises:
        ValueError: a region or radius is missing or malformed, or the objects cannot be placed
            without overlap within the retry budget.
    """
    if n < 1:
        raise ValueError(f"need n >= 1 trials, got {n=}")
    objects = list(spec.objects)
    regions = {name: _region(spec, name) for name in objects}
    missing = [name for name in objects if not spec.object_radius.get(name, -1) >= 0]
    if missing:
        raise ValueError(f"task {spec.name!r}: no valid clearance radius for {missing}")
    radii = {name: float(spec.object_radius[name]) for name in objects}
    rng = np.random.default_rng(seed)
    for _ in range(max_retries + 1):
        pools = {name: stratified_points(regions[name], n, rng) for name in objects}
        layouts = _pair(objects, pools, radii, clearance_bias, rng)
        if layouts is not None:
            break
    else:
        raise ValueError(
            f"task {spec.name!r}: cannot place {objects} without overlap in {n} trials after "
            f"{max_retries} retries (regions {regions}, clearance radii {radii}); enlarge the regions "
            "or shrink the radii"
        )
    yaw_ranges = {name: _yaw_range(spec, name) for name in objects}
    return [
        {
            "objects": {
                name: {"xy": [float(v) for v in layout[name]], "yaw": float(rng.uniform(*yaw_ranges[name]))}
                for name in objects
            }
        }
        for layout in layouts
    ]


def stratified_points(
    region: tuple[float, float, float, float], n: int, rng: np.random.Generator
) -> np.ndarray:
    """``n`` points spread evenly over a rectangle: one uniform point per grid cell, shuffled.

    Args:
        region: (x_min, x_max, y_min, y_max); a zero extent on an axis gives one cell on that axis.
        n: number of points.
        rng: the random generator.

    Returns:
        (n, 2) xy points inside the region.
    """
    x_min, x_max, y_min, y_max = region
    width, height = x_max - x_min, y_max - y_min
    if width > 0 and height > 0:
        cells_x = max(1, round(math.sqrt(n * width / height)))
    else:
        cells_x = 1 if width == 0 else n
    cells_y = max(1, math.ceil(n / cells_x))
    ix, iy = np.meshgrid(np.arange(cells_x), np.arange(cells_y), indexing="ij")
    cells = np.stack([ix.ravel(), iy.ravel()], axis=1)  # (cells_x * cells_y, 2) >= n cells
    offsets = rng.uniform(size=cells.shape)
    points = np.array([x_min, y_min]) + (cells + offsets) * np.array([width / cells_x, height / cells_y])
    return points[rng.permutation(len(points))[:n]]


def _pair(
    objects: list[str],
    pools: dict[str, np.ndarray],
    radii: dict[str, float],
    clearance_bias: float,
    rng: np.random.Generator,
) -> list[dict[str, np.ndarray]] | None:
    """Trial i takes point i of the first object; each further object draws a clear partner.

    Returns:
        One {object: (2,) xy} per trial, or None on a dead end (no clear point left for an object).
    """
    first, others = objects[0], objects[1:]
    unused = {name: list(range(len(pools[name]))) for name in others}
    layouts = []
    for point in pools[first]:
        layout = {first: point}
        for name in others:
            candidates = pools[name][unused[name]]  # (m, 2)
            clearance = np.full(len(candidates), np.inf)
            for placed, xy in layout.items():
                gap = np.linalg.norm(candidates - xy, axis=1) - radii[name] - radii[placed]
                clearance = np.minimum(clearance, gap)
            valid = np.flatnonzero(clearance > 0)
            if len(valid) == 0:
                return None
            weights = clearance[valid] + clearance_bias
            choice = valid[rng.choice(len(valid), p=weights / weights.sum())]
            layout[name] = candidates[choice]
            unused[name].pop(choice)
        layouts.append(layout)
    return layouts


def positions_document(spec: TaskLayout, n: int, seed: int) -> dict[str, Any]:
    """The JSON document of `generate_positions`, with what it was generated from."""
    return {
        "format_version": FORMAT_VERSION,
        "task": spec.name,
        "n": n,
        "seed": seed,
        "regions": {name: list(_region(spec, name)) for name in spec.objects},
        "object_radius": {name: float(spec.object_radius[name]) for name in spec.objects},
        "yaw_range": {name: list(_yaw_range(spec, name)) for name in spec.objects},
        "positions": generate_positions(spec, n, seed),
    }


def recorded_positions_document(
    spec: TaskLayout, positions: Sequence[Mapping[str, Any]], source: Mapping[str, Any]
) -> dict[str, Any]:
    """A positions document of given layouts (e.g. the starts of recorded demonstrations).

    Args:
        spec: the task the layouts belong to.
        positions: one ``{"objects": {name: {"xy": [x, y], "yaw": rad}}}`` per trial.
        source: where the layouts come from (recorded in the document as ``source``).

    Raises:
        ValueError: a layout misses one of the task's objects or is malformed.
    """
    document = {
        "format_version": FORMAT_VERSION,
        "task": spec.name,
        "n": len(positions),
        "seed": None,
        "source": dict(source),
        "regions": {name: list(_region(spec, name)) for name in spec.objects},
        "object_radius": {name: float(spec.object_radius[name]) for name in spec.objects},
        "yaw_range": {name: list(_yaw_range(spec, name)) for name in spec.objects},
        "positions": [_layout(position, spec.objects) for position in positions],
    }
    check_positions(document, spec, len(positions), where=str(source))
    return document


def check_positions(document: Mapping[str, Any], spec: TaskLayout, trials: int, where: str) -> None:
    """A positions document must be of ``spec``'s task and hold ``trials`` layouts of all its objects.

    Raises:
        ValueError: naming ``where`` (the file) and the field that is wrong.
    """
    if document.get("task") != spec.name:
        raise ValueError(f"{where}: field 'task' is {document.get('task')!r}, evaluating {spec.name!r}")
    positions = document["positions"]
    if len(positions) < trials:
        raise ValueError(f"{where}: field 'positions' holds {len(positions)} layouts, {trials} trials asked")
    for i, layout in enumerate(positions[:trials]):
        objects = layout.get("objects") if isinstance(layout, Mapping) else None
        missing = [n for n in spec.objects if not isinstance(objects, Mapping) or n not in objects]
        if missing:
            raise ValueError(f"{where}: field 'positions[{i}].objects' lacks {missing}")
        for name in spec.objects:
            pose = objects[name]
            if not (isinstance(pose, Mapping) and len(pose.get("xy", ())) == 2 and "yaw" in pose):
                raise ValueError(
                    f"{where}: field 'positions[{i}].objects.{name}' needs 'xy' [x, y] and 'yaw'"
                )


def _layout(position: Mapping[str, Any], objects: Sequence[str]) -> dict[str, Any]:
    """A layout reduced to the task's randomized objects, as floats (JSON-stable)."""
    given = position.get("objects", {})
    return {
        "objects": {
            name: {"xy": [float(v) for v in given[name]["xy"]], "yaw": float(given[name]["yaw"])}
            for name in objects
            if name in given
        }
    }


def demo_positions(
    shards: str,
    out: str,
    split: Literal["train", "val", "all"] = "train",
    n: int | None = None,
    val_episodes: float | int = 0.1,
    seed: int = 42,
    overwrite: bool = False,
) -> str:
    """Write the initial layouts of recorded simulator demonstrations as a positions file.

    ``cage evaluate --positions FILE`` then starts its trials where the demonstrations started: on
    the training split, a policy that fails there underfits (it has not learned its own data); on the
    held-out split, the same with layouts it was never trained on.

    Args:
        shards: the shard set (written by ``cage data generate``; episodes carry ``metadata.init``).
        out: the positions file to write.
        split: the data module's training or validation episodes, or all of them.
        n: layouts to keep, in episode order (default: all of the split).
        val_episodes: the data module's ``val_episodes``, to reproduce its split.
        seed: the data module's ``seed``, to reproduce its split.
        overwrite: replace the file ``out`` already holds (evaluations may have started their trials there).

    Returns:
        The path written.
    """
    from cage.data.datamodule import split_episodes
    from cage.data.manifest import resolve_shards
    from cage.data.shards import iter_episodes
    from cage.sim import task_spec
    from cage.utils import refuse_to_replace, write_atomic

    if n is not None and n < 1:
        raise ValueError(f"need n >= 1 layouts, got {n=}")
    refuse_to_replace(Path(out), overwrite, "evaluation positions")
    shard_set = resolve_shards(shards)
    train, val = split_episodes([e["index"] for e in shard_set.episodes], val_episodes, seed)
    chosen = {"train": train, "val": val, "all": sorted(train + val)}[split][:n]
    if not chosen:
        raise ValueError(f"{shards}: no episodes in split {split!r} (val_episodes={val_episodes})")
    keys = [e["key"] for e in shard_set.episodes if e["index"] in set(chosen)]
    first_camera = next(iter(shard_set.manifest["cameras"]))  # an episode decodes with at least one
    layouts, tasks = {}, set()
    for entry, episode in iter_episodes(shard_set, keys=keys, cameras=[first_camera], depth_cameras=[]):
        init = episode.metadata.get("init")
        if not isinstance(init, Mapping):
            raise ValueError(
                f"{entry['shard']} [{entry['key']}]: field 'metadata.init' is missing (not a sim demo)"
            )
        tasks.add(episode.metadata.get("task"))
        layouts[entry["index"]] = init
    if len(tasks) != 1:
        raise ValueError(
            f"{shards}: field 'metadata.task' must name one task, found {sorted(map(str, tasks))}"
        )
    source = {
        "shards": str(shards),
        "split": split,
        "episodes": chosen,
        "val_episodes": val_episodes,
        "seed": seed,
    }
    document = recorded_positions_document(task_spec(tasks.pop()), [layouts[i] for i in chosen], source)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(Path(out), to_json(document).encode())
    return str(out)


def to_json(document: Mapping[str, Any]) -> str:
    """Stable text of a positions document (same input, same bytes)."""
    return json.dumps(document, indent=2, sort_keys=True) + "\n"


def load_positions(path: str | Path) -> dict[str, Any]:
    """Read a positions document written by `to_json`.

    Raises:
        ValueError: the file is not a positions document of this format.
    """
    try:
        document = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: unreadable positions file ({error})") from None
    if not isinstance(document, dict):
        raise ValueError(f"{path}: not a positions document (a JSON object with 'positions')")
    if document.get("format_version") != FORMAT_VERSION or not isinstance(document.get("positions"), list):
        raise ValueError(f"{path}: not a positions document (format_version {FORMAT_VERSION})")
    return document


def _yaw_range(spec: TaskLayout, name: str) -> tuple[float, float]:
    if not hasattr(spec, "yaw_range"):
        return -math.pi, math.pi
    low, high = spec.yaw_range.get(name, (0.0, 0.0))  # cage.sim's convention for round objects
    return float(low), float(high)


def _region(spec: TaskLayout, name: str) -> tuple[float, float, float, float]:
    region = spec.regions.get(name)
    if region is None or len(region) != 4:
        raise ValueError(f"task {spec.name!r}: object {name!r} needs a region (x_min, x_max, y_min, y_max)")
    x_min, x_max, y_min, y_max = (float(v) for v in region)
    if not (x_max >= x_min and y_max >= y_min):
        raise ValueError(f"task {spec.name!r}: region of {name!r} has max < min: {region}")
    return x_min, x_max, y_min, y_max
