"""Generalization levels: each level changes exactly what its file says, and nothing else."""

from __future__ import annotations

import copy
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import yaml

from cage.sim import TabletopEnv, load_levels
from cage.sim.levels import FACTORS
from cage.sim.physics import Physics
from cage.sim.tasks import TASKS, task_class
from cage.sim.textures import TEXTURES

RAW = yaml.safe_load((resources.files("cage.sim") / "levels" / "default.yaml").read_text())
LEVELS = load_levels("default")
SIZE = 48


def task_objects(task: str) -> set[str]:
    bodies = set(task_class(task).bodies)
    return bodies | {"ball"} if "cup" in bodies else bodies


def scene_facts(task: str, level) -> dict[str, bytes]:
    """What each factor controls, read back from the compiled model (not from the Level)."""
    physics = Physics(task_class(task).bodies, level, SIZE)
    model = physics.model
    camera, light, table = physics.camera("fixed"), 0, physics.table_geom
    texture = model.mat_texid[model.geom_matid[table]].max()
    texels = model.tex_width[texture] * model.tex_height[texture]
    object_geoms = sorted(g for name in task_class(task).bodies for g in physics.body_geoms(name))
    object_geoms += sorted(g for g in range(model.ngeom) if model.geom(g).name.startswith("ball_"))
    return {
        "background": model.tex_data[model.tex_adr[texture] :][
            : texels * model.tex_nchannel[texture]
        ].tobytes(),
        "camera": np.concatenate(
            [model.cam_pos[camera], model.cam_quat[camera], model.cam_fovy[camera : camera + 1]]
        )
        .round(6)
        .tobytes(),
        "objects": np.concatenate(
            [
                np.concatenate(
                    [[model.geom_type[g]], model.geom_size[g], model.mat_rgba[model.geom_matid[g]]]
                )
                for g in object_geoms
            ]
        )
        .round(6)
        .tobytes(),
        "lighting": np.concatenate(
            [model.light_dir[light], model.light_diffuse[light], model.vis.headlight.ambient]
        )
        .round(6)
        .tobytes(),
    }


@pytest.mark.parametrize("task", TASKS)
def test_each_level_changes_exactly_what_its_file_says(task: str) -> None:
    assert list(LEVELS) == ["L0", "L1_bg", "L1_obj", "L1_cam", "L2"]
    base = scene_facts(task, LEVELS["L0"])
    for name, level in LEVELS.items():
        says = RAW["levels"][name] or {}
        expected = {f for f in says if f != "objects" or set(says["objects"]) & task_objects(task)}
        facts = scene_facts(task, level)
        changed = {factor for factor in FACTORS if facts[factor] != base[factor]}
        assert changed == expected, (
            f"{name} ({task}) changes {sorted(changed)}, its file says {sorted(expected)}"
        )
        assert set(level.shifted) == set(says), name


def test_l2_shifts_every_factor_to_values_no_l1_level_uses() -> None:
    l2, l1_levels = LEVELS["L2"], [LEVELS[name] for name in ("L1_bg", "L1_obj", "L1_cam")]
    assert set(l2.shifted) == {"background", "objects", "camera"}
    for l1 in l1_levels:
        assert l2.background != l1.background and l2.camera != l1.camera, l1.name
        for obj, style in l2.objects.items():
            if style != LEVELS["L0"].objects[obj]:
                assert style != l1.objects[obj], (l1.name, obj)


def render_fixed(level_name: str, task: str = "transport") -> tuple[np.ndarray, dict]:
    init = {"objects": {"block": {"xy": (0.5, 0.15), "yaw": 0.0}}}
    with TabletopEnv(task, level=LEVELS[level_name], image_size=SIZE) as env:
        obs = env.reset(init=init)
        return obs["images"]["fixed"], env.camera_params()["fixed"]


def test_background_camera_and_object_shifts_in_the_images() -> None:
    l0, l0_camera = render_fixed("L0")
    bg, bg_camera = render_fixed("L1_bg")
    obj, obj_camera = render_fixed("L1_obj")
    cam, cam_camera = render_fixed("L1_cam")
    table = np.s_[SIZE - 8 :, :]  # bottom rows: bare table in front of the workspace
    # L1_bg: another table, same camera; L1_obj: the very same table pixels, other object.
    assert np.abs(bg[table].mean((0, 1)) - l0[table].mean((0, 1))).max() > 40
    assert np.array_equal(obj[table], l0[table])
    assert not np.array_equal(obj, l0)
    for camera in (bg_camera, obj_camera):
        for key in ("intrinsics", "extrinsics"):
            np.testing.assert_array_equal(camera[key], l0_camera[key])
    # L1_cam: the fixed camera is displaced by about 16 cm and has another field of view.
    moved = np.linalg.norm(cam_camera["extrinsics"][:3, 3] - l0_camera["extrinsics"][:3, 3])
    assert 0.13 < moved < 0.20
    assert cam_camera["intrinsics"][0, 0] != pytest.approx(l0_camera["intrinsics"][0, 0])
    assert not np.array_equal(cam[table], l0[table])


def test_object_geometry_changes_only_at_object_levels() -> None:
    shapes = {name: level.objects["block"].shape for name, level in LEVELS.items()}
    assert shapes == {"L0": "box", "L1_bg": "box", "L1_obj": "sphere", "L1_cam": "box", "L2": "cylinder"}
    assert LEVELS["L1_obj"].objects["block"].size != LEVELS["L0"].objects["block"].size
    assert LEVELS["L1_obj"].objects["bowl"].size != LEVELS["L0"].objects["bowl"].size


def write_levels(tmp_path: Path, edit) -> Path:
    data = copy.deepcopy(RAW)
    edit(data)
    path = tmp_path / "levels.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_unknown_key_is_one_clear_error_naming_file_and_valid_keys(tmp_path: Path) -> None:
    path = write_levels(tmp_path, lambda d: d["levels"]["L1_bg"].update(backgruond={"texture": "wood"}))
    with pytest.raises(ValueError) as error:
        load_levels(path)
    message = str(error.value)
    assert str(path) in message and "backgruond" in message
    assert "valid keys: background, objects, camera, lighting" in message


def test_unknown_texture_lists_the_valid_textures(tmp_path: Path) -> None:
    path = write_levels(tmp_path, lambda d: d["levels"]["L1_bg"]["background"].update(texture="marble"))
    with pytest.raises(ValueError, match="marble") as error:
        load_levels(path)
    assert str(path) in str(error.value) and ", ".join(TEXTURES) in str(error.value)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d["levels"]["L1_obj"]["objects"].update(knife={"size": 0.1}), "valid keys: block, cup"),
        (
            lambda d: d["levels"]["L1_obj"]["objects"]["block"].update(shape="torus"),
            "valid shapes: box, sphere",
        ),
        (
            lambda d: d["levels"]["L1_obj"]["objects"]["block"].update(colour=[1, 0, 0]),
            "valid keys: shape, size",
        ),
        (lambda d: d["levels"]["L1_cam"]["camera"].update(fovy="wide"), "fovy = 'wide' is not a float"),
        (lambda d: d["base"]["objects"]["block"].update(size=0.2), r"outside \[0.03, 0.07\]"),
    ],
)
def test_bad_values_name_the_field(tmp_path: Path, edit, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        load_levels(write_levels(tmp_path, edit))


def test_user_files_load_and_unknown_names_are_refused(tmp_path: Path) -> None:
    path = write_levels(tmp_path, lambda d: d.update(levels={"mine": {"background": {"texture": "wood"}}}))
    mine = load_levels(path)["mine"]
    assert mine.background.texture == "wood" and mine.shifted == ("background",)
    assert mine.camera == LEVELS["L0"].camera and mine.objects == LEVELS["L0"].objects
    with pytest.raises(ValueError, match="not a built-in name"):
        load_levels("nonexistent")
