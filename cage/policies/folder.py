"""The policy folder: what `DiffusionPolicy.save_pretrained` writes and `from_pretrained` reads.

- ``config.json``: ``class_path`` and ``init_args`` that rebuild the policy;
- ``model.safetensors``: every weight except frozen pretrained ones, which the config references by name
  or path (DINOv2 is loaded again through ``from_pretrained``);
- ``normalizer.json``: the action codec's bounds and the derived ``xyz_scale``;
- ``manifest.json``: the training data's manifest (cameras, image size, calibration), when known;
- extra text files, e.g. the resolved training config and ``training.json``.

No pickle anywhere: JSON and safetensors only. A folder is written under a temporary name and renamed.
"""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from cage.utils import atomic_directory, read_json_object

if TYPE_CHECKING:
    from cage.policies.base import DiffusionPolicy

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
NORMALIZER_NAME = "normalizer.json"
MANIFEST_NAME = "manifest.json"


def save_policy(
    policy: DiffusionPolicy, folder: str | Path, extra_files: dict[str, str] | None = None
) -> Path:
    """Write ``policy`` as a policy folder, atomically; ``extra_files`` maps file names to their text."""
    referenced = policy.referenced_state_keys()
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items() if k not in referenced}
    with atomic_directory(Path(folder)) as tmp:
        save_file(state, str(tmp / WEIGHTS_NAME), metadata={"format": "pt"})
        (tmp / CONFIG_NAME).write_text(json.dumps(policy.policy_config(), indent=2))
        (tmp / NORMALIZER_NAME).write_text(json.dumps(policy.action_codec.bounds(), indent=2))
        if policy.data_manifest is not None:
            (tmp / MANIFEST_NAME).write_text(json.dumps(policy.data_manifest, indent=2))
        for name, text in (extra_files or {}).items():
            (tmp / name).write_text(text)
    return Path(folder)


def load_policy(
    folder: str | Path, base: type[DiffusionPolicy], map_location: str | torch.device, inference: bool
) -> DiffusionPolicy:
    """Rebuild the policy of a folder; its class must be ``base`` or a subclass (see `from_pretrained`)."""
    folder = Path(folder)
    policy = build_policy(folder, base)
    try:
        state = per_axis_reach(load_file(str(folder / WEIGHTS_NAME), device=str(map_location)))
    except (OSError, SafetensorError) as exc:  # missing, truncated, not safetensors
        raise ValueError(f"{folder / WEIGHTS_NAME}: cannot read the weights ({exc})") from exc
    missing, unexpected = policy.load_state_dict(state, strict=False)
    missing = set(missing) - policy.referenced_state_keys()
    if "action_codec.reach" in missing and policy.action_codec.representation == "absolute":
        missing.remove("action_codec.reach")  # absolute xyz never used it
    elif "action_codec.reach" in missing:
        raise ValueError(
            f"{folder / WEIGHTS_NAME}: no 'action_codec.reach': exported by an older cage that scaled "
            "relative actions by the workspace box's extent per axis; its actions would decode wrongly "
            "here. Retrain, or decode with that version."
        )
    if missing or unexpected:
        raise KeyError(
            f"{folder / WEIGHTS_NAME}: weights do not match {type(policy).__qualname__}: "
            f"missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}"
        )
    _check_normalizer(folder / NORMALIZER_NAME, policy.action_codec.bounds())
    manifest_path = folder / MANIFEST_NAME
    if manifest_path.is_file():
        policy.data_manifest = read_json_object(manifest_path)
    policy = policy.to(map_location)
    if inference:
        policy.eval()
        policy.prepare_for_inference()
    return policy


def build_policy(folder: str | Path, base: type[DiffusionPolicy]) -> DiffusionPolicy:
    """The policy a folder's config.json describes, with fresh weights (build it under
    ``torch.device("meta")`` to count parameters without reading anything)."""
    config_path = Path(folder) / CONFIG_NAME
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: not a cage policy folder (no {CONFIG_NAME})")
    config = read_json_object(config_path)
    if not isinstance(config.get("class_path"), str):
        raise ValueError(f"{config_path}: needs 'class_path', the policy's class (cage.policies.CAGE)")
    if not isinstance(config.get("init_args", {}), dict):
        raise ValueError(f"{config_path}: 'init_args' must be an object of the class's arguments")
    policy_cls = policy_class(config["class_path"], base)
    if policy_cls is None:
        raise TypeError(f"{config_path}: class_path {config['class_path']!r} is not a {base.__name__}")
    try:
        return policy_cls(**config.get("init_args", {}))
    except (TypeError, ValueError) as exc:  # an argument the class does not take, or a bad value
        raise type(exc)(f"{config_path}: init_args: {exc}") from exc


def policy_on_meta(folder: str | Path) -> DiffusionPolicy:
    """A folder's policy built on the meta device: its cameras, horizons and data spec, no weights read."""
    from cage.policies.base import DiffusionPolicy

    with torch.device("meta"):
        return build_policy(folder, DiffusionPolicy)


def policy_class(class_path: str, base: type[DiffusionPolicy]) -> type[DiffusionPolicy] | None:
    """The class a ``class_path`` names (``cage.policies.CAGE``), or None unless it subclasses ``base``."""
    module_name, _, class_name = str(class_path).rpartition(".")
    try:
        found = getattr(importlib.import_module(module_name), class_name, None)
    except ImportError:
        return None
    return found if isinstance(found, type) and issubclass(found, base) else None


def jsonable_config(value: Any) -> Any:
    """Hyper-parameters as JSON: tuples become lists, keys strings; non-finite floats are refused."""
    if isinstance(value, dict):
        return {str(k): jsonable_config(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable_config(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"cannot export a non-finite hyper-parameter {value!r}")
    return value


def per_axis_reach(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A state dict with the codec's ``reach`` as 3 per-axis values (it was one scalar for every axis
    before): the same normalization, in the buffer's current shape. Changes ``state`` in place."""
    key = "action_codec.reach"
    if key in state and state[key].ndim == 0:
        state[key] = state[key].expand(3).clone()
    return state


def _check_normalizer(path: Path, bounds: dict[str, Any]) -> None:
    """The folder's normalizer.json must describe the normalization this code applies to its weights."""
    if not path.is_file():
        return
    written = read_json_object(path)
    if "xyz_scale" not in written:
        if bounds["representation"] == "absolute":
            return  # absolute xyz was always mapped box -> [-1, 1]
        raise ValueError(
            f"{path}: no field 'xyz_scale': exported by an older cage whose relative actions were scaled "
            f"2x larger; its actions would decode wrongly here. Retrain, or decode with that version."
        )
    # The box and the width clip commands in deployment (`cage deploy` reads them here), the weights'
    # bounds decode: both must be one normalization.
    for name in ("representation", "xyz_scale", "workspace_low", "workspace_high", "width_max"):
        if name in written and not _same(written[name], bounds[name]):
            raise ValueError(
                f"{path}: field {name!r} is {written[name]}, but the weights' bounds give {bounds[name]}: "
                "the folder's files disagree"
            )


def _same(written: Any, expected: Any) -> bool:
    if isinstance(expected, str) or isinstance(written, str):
        return written == expected
    try:
        return torch.allclose(
            torch.tensor(written, dtype=torch.float64), torch.tensor(expected, dtype=torch.float64), rtol=1e-5
        )
    except (TypeError, ValueError, RuntimeError):  # another shape, not numbers
        return False
