"""Evaluation positions: deterministic from (task, N, seed), inside the regions, stratified, no overlap."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from cage.evaluation.positions import generate_positions, load_positions, positions_document, to_json


@dataclass(frozen=True)
class Layout:
    """The layout part of a cage.sim TaskSpec."""

    name: str
    objects: tuple[str, ...]
    regions: dict = field(default_factory=dict)
    object_radius: dict = field(default_factory=dict)


# Three objects in overlapping regions, as in dumping (cup, bowl, target board).
DUMPING_LIKE = Layout(
    "dumping",
    ("cup", "bowl", "board"),
    regions={"cup": (0.35, 0.6, 0.0, 0.3), "bowl": (0.35, 0.65, -0.25, 0.15), "board": (0.3, 0.6, -0.3, 0.0)},
    object_radius={"cup": 0.045, "bowl": 0.08, "board": 0.07},
)


def test_same_seed_same_json_and_another_seed_differs() -> None:
    first = to_json(positions_document(DUMPING_LIKE, 15, seed=0))
    assert first == to_json(positions_document(DUMPING_LIKE, 15, seed=0))
    assert first != to_json(positions_document(DUMPING_LIKE, 15, seed=1))


def test_positions_lie_in_their_regions_and_never_overlap() -> None:
    positions = generate_positions(DUMPING_LIKE, 15, seed=3)
    assert len(positions) == 15
    for position in positions:
        objects = position["objects"]
        assert set(objects) == set(DUMPING_LIKE.objects)
        for name, pose in objects.items():
            x_min, x_max, y_min, y_max = DUMPING_LIKE.regions[name]
            assert x_min <= pose["xy"][0] <= x_max and y_min <= pose["xy"][1] <= y_max
            assert -math.pi <= pose["yaw"] < math.pi
        for a, b in itertools.combinations(objects, 2):
            distance = math.dist(objects[a]["xy"], objects[b]["xy"])
            assert distance > DUMPING_LIKE.object_radius[a] + DUMPING_LIKE.object_radius[b]


def test_one_point_per_grid_cell() -> None:
    """16 trials over a square region: a 4 x 4 grid with exactly one position per cell."""
    square = Layout("transport", ("block",), {"block": (0.3, 0.5, 0.1, 0.3)}, {"block": 0.02})
    xy = np.array([p["objects"]["block"]["xy"] for p in generate_positions(square, 16, seed=0)])
    cells = np.floor((xy - [0.3, 0.1]) / 0.05).astype(int)
    assert sorted(map(tuple, cells)) == [(i, j) for i in range(4) for j in range(4)]
    # Shuffled: the trial order does not walk the grid.
    assert list(map(tuple, cells)) != sorted(map(tuple, cells))


def test_impossible_layout_raises_one_clear_error() -> None:
    crowded = Layout(
        "crowded",
        ("a", "b"),
        {"a": (0.4, 0.45, 0.0, 0.05), "b": (0.4, 0.45, 0.0, 0.05)},
        {"a": 0.1, "b": 0.1},
    )
    with pytest.raises(ValueError, match=r"cannot place \['a', 'b'\] without overlap"):
        generate_positions(crowded, 5, seed=0, max_retries=5)
    with pytest.raises(ValueError, match="needs a region"):
        generate_positions(Layout("t", ("a",), {}, {"a": 0.1}), 5)
    with pytest.raises(ValueError, match="clearance radius"):
        generate_positions(Layout("t", ("a",), {"a": (0, 1, 0, 1)}, {}), 5)


def test_document_round_trips(tmp_path: Path) -> None:
    document = positions_document(DUMPING_LIKE, 4, seed=7)
    path = tmp_path / "positions.json"
    path.write_text(to_json(document))
    assert load_positions(path) == document
    assert document["task"] == "dumping" and document["n"] == 4 and document["seed"] == 7
    path.write_text('{"positions": 3}')
    with pytest.raises(ValueError, match="not a positions document"):
        load_positions(path)


@dataclass(frozen=True)
class LayoutWithYaw(Layout):
    yaw_range: dict = field(default_factory=dict)


def test_yaw_is_drawn_over_the_tasks_yaw_range_when_it_has_one() -> None:
    spec = LayoutWithYaw(
        "t", ("ball", "box"), {"ball": (0.3, 0.4, 0.0, 0.1), "box": (0.5, 0.6, 0.0, 0.1)},
        {"ball": 0.02, "box": 0.02}, yaw_range={"box": (0.0, 0.5)},  # the ball is round: yaw 0
    )  # fmt: skip
    positions = generate_positions(spec, 10, seed=0)
    assert all(p["objects"]["ball"]["yaw"] == 0.0 for p in positions)
    assert all(0.0 <= p["objects"]["box"]["yaw"] <= 0.5 for p in positions)
    assert positions_document(spec, 10, 0)["yaw_range"] == {"ball": [0.0, 0.0], "box": [0.0, 0.5]}
