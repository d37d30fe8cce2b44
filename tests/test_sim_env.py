"""cage.sim.TabletopEnv: headless rendering, observation layout, camera geometry, control, input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cage.data.actions import matrix_to_rot6d as torch_matrix_to_rot6d
from cage.data.actions import rot6d_to_matrix as torch_rot6d_to_matrix
from cage.sim import TASKS, TabletopEnv, task_spec
from cage.sim.geometry import axis_angle, matrix_to_rot6d, pose10, rot6d_to_matrix
from cage.sim.render import select_gl_backend
from cage.sim.scene import HOME_ROTATION, MAX_WIDTH

SIZE = 48


@pytest.fixture(scope="module")
def env():
    with TabletopEnv("transport", level="L0", image_size=SIZE, seed=0) as env:
        yield env


def test_renders_headless_with_the_contract_layout(env: TabletopEnv) -> None:
    obs = env.reset()
    assert set(obs) == {"images", "depth", "proprio"}
    for camera in ("fixed", "in_hand"):
        image = obs["images"][camera]
        assert image.shape == (SIZE, SIZE, 3) and image.dtype == np.uint8
        assert image.std() > 5, f"{camera} image is flat: nothing rendered"
    depth = obs["depth"]["fixed"]
    assert depth.shape == (SIZE, SIZE) and depth.dtype == np.uint16
    assert 300 < np.median(depth) < 2000, "the table is 0.3-2 m from the fixed camera"
    assert obs["proprio"].shape == (10,) and obs["proprio"].dtype == np.float32
    assert obs["images"]["fixed"] is not obs["images"]["in_hand"]


def test_backend_selection_keeps_the_users_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert select_gl_backend() == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    assert select_gl_backend() in ("egl", "osmesa")


def test_depth_intrinsics_and_extrinsics_agree_with_the_scene(env: TabletopEnv) -> None:
    obs = env.reset(init={"objects": {"block": {"xy": (0.5, 0.15), "yaw": 0.0}}})
    params = env.camera_params()["fixed"]
    k, camera_to_base = params["intrinsics"], params["extrinsics"]
    assert k.shape == (3, 3) and camera_to_base.shape == (4, 4)
    np.testing.assert_allclose(camera_to_base[3], (0, 0, 0, 1))
    # Back-project the bottom rows (bare table, next to the camera): they lie on z = 0.
    depth = obs["depth"]["fixed"].astype(np.float64) / 1000.0
    v, u = np.mgrid[SIZE - 8 : SIZE, 0:SIZE]
    z = depth[v, u]
    points = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z, np.ones_like(z)], -1)
    base = points.reshape(-1, 4) @ camera_to_base.T
    assert np.abs(base[:, 2]).max() < 0.004, "table points must back-project onto z = 0"
    # Project the block's top centre into the image: the depth there is the block's distance.
    size = env.object_size("block")
    top = np.array([0.5, 0.15, size, 1.0])
    in_camera = np.linalg.inv(camera_to_base) @ top
    u_px, v_px = (k @ (in_camera[:3] / in_camera[2]))[:2]
    assert abs(depth[round(v_px), round(u_px)] - in_camera[2]) < 0.01
    assert 0 <= u_px < SIZE and 0 <= v_px < SIZE


def test_the_gripper_follows_absolute_targets(env: TabletopEnv) -> None:
    env.reset()
    target_rotation = axis_angle(np.array([0.0, 0.0, 1.0]), 0.4) @ HOME_ROTATION
    target = pose10(np.array([0.55, -0.10, 0.20]), target_rotation, 0.03)
    for _ in range(15):  # the per-tick limits take a few ticks to cover the distance
        obs = env.step(target)
    proprio = obs["proprio"].astype(np.float64)
    np.testing.assert_allclose(proprio[:3], target[:3], atol=0.005)
    np.testing.assert_allclose(rot6d_to_matrix(proprio[3:9]), target_rotation, atol=0.02)
    assert abs(proprio[9] - 0.03) < 0.003
    # One tick never moves the target by more than the limit, however far the command.
    before = env.target_pose()[0]
    env.step(pose10(np.array([0.3, 0.3, 0.3]), target_rotation, 0.03))
    assert np.linalg.norm(env.target_pose()[0] - before) <= 0.05 + 1e-9


def test_the_fingers_stay_on_their_travel_when_the_gripper_is_dragged_across_the_table(
    env: TabletopEnv,
) -> None:
    # A policy may press the open gripper onto the table and move on (the control box allows TCP z = 0,
    # where the finger tips are 1.5 cm into the table). Soft travel limits once let friction drag both
    # fingers 10 cm off the palm here, which no gripper can do.
    env.reset(init={"objects": {"block": {"xy": (0.6, 0.3), "yaw": 0.0}}})
    down = [(-0.1, MAX_WIDTH)] * 20
    pressed = down + [(y, MAX_WIDTH) for y in np.linspace(-0.1, 0.2, 30)] + [(0.2, 0.0)] * 10  # (y, width)
    travel = []
    for y, width in pressed:
        env.step(pose10(np.array([0.45, y, 0.0]), HOME_ROTATION, width))
        travel.append(env.physics.finger_positions())
    travel = np.array(travel)
    assert env.tcp_pose()[0][1] > 0.15, "the gripper was dragged along"
    assert travel.min() > -0.003 and travel.max() < MAX_WIDTH / 2 + 0.003, (travel.min(), travel.max())


def test_rot6d_matches_the_training_convention() -> None:
    rotation = axis_angle(np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5]), 1.1)
    ours = matrix_to_rot6d(rotation)
    np.testing.assert_allclose(ours, torch_matrix_to_rot6d(torch.from_numpy(rotation)).numpy())
    decoded = torch_rot6d_to_matrix(torch.from_numpy(ours)).numpy()
    np.testing.assert_allclose(rot6d_to_matrix(ours), decoded, atol=1e-12)
    np.testing.assert_allclose(decoded, rotation, atol=1e-12)


def test_bad_inputs_raise_clear_errors(env: TabletopEnv) -> None:
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(10,\)"):
        env.step(np.zeros(9))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(10, np.nan))
    with pytest.raises(ValueError, match="rot6d"):
        env.step(np.zeros(10))
    with pytest.raises(ValueError, match=r"exactly \['block'\]"):
        env.reset(init={"objects": {"cup": {"xy": (0.5, 0.0), "yaw": 0.0}}})
    with pytest.raises(ValueError, match="unknown task 'stacking'; valid tasks: transport, dumping"):
        TabletopEnv("stacking")


def test_task_specs_follow_the_contract() -> None:
    assert TASKS == ("transport", "dumping")
    assert task_spec("transport").stages == ("reach", "grasp", "drop")
    assert task_spec("dumping").stages == ("grasp", "pour", "place")
    for task in TASKS:
        spec = task_spec(task)
        assert set(spec.regions) == set(spec.object_radius) == set(spec.objects)
        for x_min, x_max, y_min, y_max in spec.regions.values():
            assert 0.3 <= x_min < x_max <= 0.75 and -0.3 <= y_min < y_max <= 0.3
    assert task_spec("transport").regions["block"][2] > 0, "the object starts in the left half (+y)"
