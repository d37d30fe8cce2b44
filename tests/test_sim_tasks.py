"""Tasks and experts: the scripted experts succeed, and stages are judged right on success and on failure."""

from __future__ import annotations

import numpy as np
import pytest

from cage.sim import TabletopEnv
from cage.sim.experts import dumping as dumping_expert
from cage.sim.experts import make_expert, run_expert, seeded_rollout
from cage.sim.experts import transport as transport_expert
from cage.sim.geometry import rot6d_to_matrix, rotation_angle
from cage.sim.scene import MAX_WIDTH
from cage.sim.tasks import sample_init
from cage.sim.tasks.base import overlaps
from cage.sim.tasks.transport import LEFT_HALF

SIZE = 32  # images are not looked at here; the smallest size keeps rendering cheap


@pytest.fixture(scope="module")
def transport():
    with TabletopEnv("transport", level="L0", image_size=SIZE) as env:
        yield env


@pytest.fixture(scope="module")
def dumping():
    with TabletopEnv("dumping", level="L0", image_size=SIZE) as env:
        yield env


class NeverCloses:
    """The transport expert with its gripper width command held open."""

    def __init__(self, expert) -> None:
        self.expert = expert

    def __getattr__(self, name):
        return getattr(self.expert, name)

    def act(self) -> np.ndarray:
        action = self.expert.act()
        action[9] = MAX_WIDTH
        return action


@pytest.mark.parametrize("seed", [0, 1])
def test_transport_expert_succeeds_and_stages_come_in_order(transport: TabletopEnv, seed: int) -> None:
    rng = np.random.default_rng(seed)
    transport.reset(sample_init(transport.spec, rng))
    expert = make_expert(transport, rng)
    expert.reset()
    first_tick = {}
    while not expert.done and transport.steps < transport.spec.max_steps:
        transport.step(expert.act())
        for stage, reached in transport.stages().items():
            if reached:
                first_tick.setdefault(stage, transport.steps)
        if transport.task_info()["held"]:
            assert not transport.stages()["drop"], "nothing is dropped while it is held"
    assert transport.success, transport.stages()
    assert 1 < first_tick["reach"] < first_tick["grasp"] < first_tick["drop"]
    assert transport.task_info()["object_xyz"][1] < 0, "the object ends in the right half (-y)"


def test_dumping_expert_succeeds_and_reports_the_balls(dumping: TabletopEnv) -> None:
    rollout = seeded_rollout(dumping, seed=0)
    assert rollout.success, (rollout.stages, rollout.info)
    assert rollout.info["balls_total"] == 10
    assert rollout.info["balls_in_bowl"] >= 5 and rollout.info["balls_in_cup"] <= 2
    # Pouring is a 6-DoF motion: the commanded cup axis (tool x) turns well past horizontal.
    cup_axes = np.stack([rot6d_to_matrix(action[3:9])[:, 0] for action in rollout.actions])
    assert np.degrees(np.arccos(cup_axes[:, 2].min())) > 110
    assert cup_axes[0, 2] < 0.5 < cup_axes[-1, 2], "starts top-down, ends with the cup upright"


def test_the_dumping_experts_turn_to_the_side_is_one_motion_whatever_the_headings_sign(
    dumping: TabletopEnv,
) -> None:
    # Home and the side grasp are half a turn apart: without a fixed rotation on the way, the shorter arc
    # flips with the heading's sign and the gripper swings its fingers to the left or to the right.
    headings = []
    for seed in (0, 2):
        rollout = seeded_rollout(dumping, seed)
        closed = int(np.flatnonzero(rollout.actions[:, 9] == 0.0)[0])
        rotations = [rot6d_to_matrix(action[3:9]) for action in rollout.actions[: closed + 1]]
        headings.append(np.arctan2(rotations[-1][1, 2], rotations[-1][0, 2]))
        closest = min(rotation_angle(rotation, dumping_expert.TURN_ROTATION) for rotation in rotations)
        assert closest < 1e-3, f"seed {seed}: the turn misses TURN_ROTATION by {np.degrees(closest):.1f} deg"
    assert headings[0] * headings[1] < 0, f"headings of one sign: {np.degrees(headings)}"


def test_the_transport_expert_lets_go_over_the_drop_region_at_carrying_height(transport: TabletopEnv) -> None:
    # Revision 3: lowered to the table first, a policy that had lifted too little pressed the block into
    # it and never opened; a release at carrying height needs no judging of the height above the table.
    for seed in (0, 1):
        actions = seeded_rollout(transport, seed).actions
        closed = np.flatnonzero(actions[:, 9] == 0.0)
        release = closed[-1] + 1  # the first command that opens again
        grasp_z, release_z = actions[closed[0], 2], actions[release, 2]
        assert release_z - grasp_z > 0.10, f"seed {seed}: let go {release_z - grasp_z:.3f} m above the grasp"
        x_min, x_max, y_min, y_max = transport_expert.DROP_REGION
        assert x_min <= actions[release, 0] <= x_max and y_min <= actions[release, 1] <= y_max


def test_a_gripper_that_never_closes_reaches_but_does_not_grasp(transport: TabletopEnv) -> None:
    rng = np.random.default_rng(3)
    init = sample_init(transport.spec, rng)
    rollout = run_expert(transport, NeverCloses(make_expert(transport, rng)), init)
    assert rollout.stages == {"reach": True, "grasp": False, "drop": False}
    assert not rollout.success
    x, y, _ = rollout.info["object_xyz"]
    assert LEFT_HALF[0] - 0.02 < x < LEFT_HALF[1] + 0.02 and y > 0, "the object stayed in the left half"


def test_an_object_released_in_the_left_half_is_not_dropped(
    transport: TabletopEnv, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(transport_expert, "DROP_REGION", (0.45, 0.6, 0.12, 0.2))
    rollout = seeded_rollout(transport, seed=4)
    assert rollout.stages == {"reach": True, "grasp": True, "drop": False}
    assert not rollout.info["held"] and rollout.info["object_xyz"][1] > 0.1


def test_placing_the_cup_without_pouring_counts_no_later_stage(
    dumping: TabletopEnv, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(dumping_expert, "TILT_DEGREES", (0.0, 0.0))
    rollout = seeded_rollout(dumping, seed=0)
    # Without the tilt the upright cup dips into the bowl at the pour pose: balls in the cup do not count
    # as in the bowl. The cup ends upright on the pad, but stages count in order: no pour, no place.
    assert rollout.stages == {"grasp": True, "pour": False, "place": False}
    assert rollout.info["balls_in_bowl"] == 0 and rollout.info["balls_in_cup"] >= 8
    assert dumping.task.conditions()["place"], "the place condition itself holds"


def test_random_initial_states_respect_regions_and_clearance(dumping: TabletopEnv) -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        init = sample_init(dumping.spec, rng)["objects"]
        assert not overlaps(dumping.spec, init)
        for name, pose in init.items():
            x_min, x_max, y_min, y_max = dumping.spec.regions[name]
            assert x_min <= pose["xy"][0] <= x_max and y_min <= pose["xy"][1] <= y_max
