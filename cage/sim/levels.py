"""Generalization levels as data: the appearance of the scene at L0, L1_bg, L1_obj, L1_cam and L2.

A levels file (YAML) has two sections. ``base`` describes the training scene completely; every entry
of ``levels`` lists only what it changes, field by field, and inherits the rest from ``base``, so a
level changes exactly what its file says and nothing else::

    base:
      background: {texture: green_felt}
      camera: {position: [x, y, z], lookat: [x, y, z], fovy: 42.0}   # the fixed camera, robot frame
      lighting: {direction: [x, y, z], diffuse: 0.7, ambient: 0.3}
      objects:
        block: {shape: box, size: 0.045, rgba: [r, g, b, a]}          # size: edge or diameter, m
        ...
    levels:
      L0: {}
      L1_bg: {background: {texture: white_leather}}

The built-in file is ``cage/sim/levels/default.yaml`` (``load_levels("default")``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from cage.sim.textures import TEXTURES

BUILTIN = ("default",)
FACTORS = ("background", "objects", "camera", "lighting")

# What each object of the scene may look like: allowed shapes and the range of `size` (metres). The
# ranges keep every variant graspable by the 0.10 m gripper and the ball count of the cup meaningful.
OBJECT_SHAPES: dict[str, tuple[str, ...]] = {
    "block": ("box", "sphere", "cylinder"),  # transport: the object to carry
    "cup": ("cup",),  # dumping: the cup holding the balls
    "ball": ("sphere",),  # dumping: the balls
    "bowl": ("bowl",),  # dumping: where the balls go
    "pad": ("box",),  # dumping: the cardboard target area for the cup
}
OBJECT_SIZES: dict[str, tuple[float, float]] = {
    "block": (0.03, 0.07),
    "cup": (0.06, 0.075),
    "ball": (0.014, 0.02),
    "bowl": (0.13, 0.22),
    "pad": (0.10, 0.20),
}


@dataclass(frozen=True)
class ObjectStyle:
    """Look and geometry of one object: ``shape`` (see OBJECT_SHAPES), ``size`` (m), ``rgba`` in [0, 1]."""

    shape: str
    size: float
    rgba: tuple[float, float, float, float]


@dataclass(frozen=True)
class CameraView:
    """The fixed camera: ``position`` and ``lookat`` in the robot base frame (m), vertical ``fovy`` (deg)."""

    position: tuple[float, float, float]
    lookat: tuple[float, float, float]
    fovy: float


@dataclass(frozen=True)
class Lighting:
    """One directional light (``direction`` it shines along) plus ambient light, intensities in [0, 1]."""

    direction: tuple[float, float, float]
    diffuse: float
    ambient: float


@dataclass(frozen=True)
class Background:
    """The table surface: a procedural ``texture`` from `cage.sim.textures.TEXTURES`."""

    texture: str


@dataclass(frozen=True)
class Level:
    """The appearance of one generalization level.

    Attributes:
        name: the level's key in its file (``L0``, ``L1_bg``, ...).
        background: the table texture.
        objects: object name -> style (every object of OBJECT_SHAPES).
        camera: the fixed camera.
        lighting: the lights.
        shifted: the factors (of FACTORS) that differ from the file's ``base``, e.g. ``("background",)``.
        source: the file it was loaded from.
    """

    name: str
    background: Background
    objects: dict[str, ObjectStyle]
    camera: CameraView
    lighting: Lighting
    shifted: tuple[str, ...] = ()
    source: str = ""


_SECTIONS: dict[str, type] = {"background": Background, "camera": CameraView, "lighting": Lighting}


def load_levels(name_or_path: str | Path = "default") -> dict[str, Level]:
    """Load a levels file: a built-in name (BUILTIN) or a path to a YAML file.

    Returns:
        Level name -> Level, in file order.

    Raises:
        ValueError: on an unknown file, key, object, shape or texture, or a bad value; the message names
            the file and the field, and lists the valid choices.
    """
    if str(name_or_path) in BUILTIN:
        resource = resources.files("cage.sim") / "levels" / f"{name_or_path}.yaml"
        where, text = str(resource), resource.read_text()
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ValueError(
                f"levels {str(name_or_path)!r}: not a built-in name ({', '.join(BUILTIN)}) nor a YAML file"
            )
        where, text = str(path), path.read_text()
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{where}: not valid YAML ({exc})") from exc
    return parse_levels(data, where)


def parse_levels(data: Any, where: str = "<levels>") -> dict[str, Level]:
    """Levels from the parsed content of a levels file (see the module docstring); ``where`` names it."""
    _mapping(data, where, "the file", required=("base", "levels"), allowed=("base", "levels"))
    _mapping(data["base"], where, "base", required=FACTORS, allowed=FACTORS)
    base = _level("base", data["base"], where, "base")
    levels_data = _mapping(data["levels"], where, "levels")
    if not levels_data:
        raise ValueError(f"{where}: 'levels' is empty; define at least one level (e.g. L0: {{}})")
    levels = {}
    for name, overrides in levels_data.items():
        field = f"levels.{name}"
        overrides = _mapping({} if overrides is None else overrides, where, field, allowed=FACTORS)
        merged = {factor: _merge(data["base"][factor], overrides.get(factor)) for factor in FACTORS}
        level = _level(str(name), merged, where, field)
        shifted = tuple(f for f in FACTORS if getattr(level, f) != getattr(base, f))
        levels[str(name)] = dataclasses.replace(level, shifted=shifted, source=where)
    return levels


def _merge(base: Any, override: Any) -> Any:
    """``override`` on top of ``base``, mapping by mapping; anything else replaces."""
    if isinstance(base, dict) and isinstance(override, dict):
        return {**base, **{k: _merge(base.get(k), v) for k, v in override.items()}}
    return base if override is None else override


def _level(name: str, data: dict, where: str, field: str) -> Level:
    sections = {key: _section(cls, data[key], where, f"{field}.{key}") for key, cls in _SECTIONS.items()}
    if sections["background"].texture not in TEXTURES:
        raise ValueError(
            f"{where}: {field}.background.texture {sections['background'].texture!r} is unknown; "
            f"valid textures: {', '.join(TEXTURES)}"
        )
    objects = _mapping(
        data["objects"], where, f"{field}.objects", required=OBJECT_SHAPES, allowed=OBJECT_SHAPES
    )
    styles = {obj: _object(obj, objects[obj], where, f"{field}.objects.{obj}") for obj in OBJECT_SHAPES}
    return Level(name=name, objects=styles, **sections)


def _object(obj: str, data: Any, where: str, field: str) -> ObjectStyle:
    style = _section(ObjectStyle, data, where, field)
    if style.shape not in OBJECT_SHAPES[obj]:
        raise ValueError(
            f"{where}: {field}.shape {style.shape!r} is unknown; "
            f"valid shapes: {', '.join(OBJECT_SHAPES[obj])}"
        )
    low, high = OBJECT_SIZES[obj]
    if not low <= style.size <= high:
        raise ValueError(f"{where}: {field}.size {style.size} is outside [{low}, {high}] m")
    if not all(0.0 <= c <= 1.0 for c in style.rgba):
        raise ValueError(f"{where}: {field}.rgba {list(style.rgba)} must lie in [0, 1]")
    return style


def _section(cls: type, data: Any, where: str, field: str) -> Any:
    """Instantiate dataclass ``cls`` from a mapping, checking keys and value types."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    data = _mapping(data, where, field, required=fields, allowed=fields)
    values = {}
    for key, value in data.items():
        kind = fields[key].type
        if kind == "str":
            ok = isinstance(value, str)
        elif kind == "float":
            ok = _is_number(value)
            value = float(value) if ok else value
        else:  # a tuple of floats, of the length the annotation says
            ok = isinstance(value, list) and len(value) == kind.count("float") and all(map(_is_number, value))
            value = tuple(float(v) for v in value) if ok else value
        if not ok:
            raise ValueError(f"{where}: {field}.{key} = {value!r} is not a {kind}")
        values[key] = value
    return cls(**values)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _mapping(data: Any, where: str, field: str, required=(), allowed=None) -> dict:
    if not isinstance(data, dict):
        raise ValueError(f"{where}: {field} must be a mapping, got {type(data).__name__}")
    if allowed is not None:
        unknown = [str(k) for k in data if k not in allowed]
        if unknown:
            raise ValueError(
                f"{where}: unknown key(s) {', '.join(unknown)} in {field}; valid keys: {', '.join(allowed)}"
            )
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{where}: {field} is missing {', '.join(missing)}")
    return data
