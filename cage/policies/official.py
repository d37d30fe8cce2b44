"""Checkpoints trained with the official CAGE code (cage-policy/CAGE) as ordinary policy folders.

The official code writes either the full policy state dict (``model.safetensors``, or a ``model.bin``) or,
through ``merge_weight.py --unmerge``, a folder ``unmerged_ckpt/`` holding ``model.safetensors`` without
the encoders' frozen DINOv2 bases plus one peft adapter folder ``<camera>_obs_encoder_lora/`` per camera.
Either becomes a `CAGE` with the same weights, tensor by tensor, and the official inference's conventions:
its workspace constants and its ``rel`` action representation (`ActionCodec`'s ``relative_normalized``),
its DDIM steps, and its camera order (fixed, then in-hand).

The official code gives each camera its own deep copy of DINOv2; here the cameras share one frozen base,
so the copies must be identical (they are unless something trained them).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import yaml
from safetensors.torch import load_file

from cage.policies.cage import CAGE

# The official workspace box and gripper range (utils/constants.py): its normalization, not data statistics.
OFFICIAL_WORKSPACE_LOW = (0.0, -0.5, 0.0)
OFFICIAL_WORKSPACE_HIGH = (1.0, 0.5, 0.3)
OFFICIAL_WIDTH_MAX = 0.11
# Official config switch -> (camera here, encoder key there), in the official (sorted) order.
OFFICIAL_CAMERAS = (("use_fixed", "fixed", "fixed_obs"), ("use_in_hand", "in_hand", "in_hand_obs"))
# Its perceiver's attention heads are not configurable (TransformerBlock's default).
OFFICIAL_PERCEIVER_HEADS = 8
OFFICIAL_REPRESENTATIONS = {"rel": "relative_normalized", "abs": "absolute"}

# Official name -> ours, applied in order. The norms are renamed first, while their block's name still
# says which block they belong to (ResNet blocks keep norm1 / norm2).
_RENAMES: tuple[tuple[str, str], ...] = (
    (r"^obs_time_emb$", "obs_time_embedding"),
    (r"^obs_type_emb$", "camera_embedding"),
    (r"(attentions\.\d+|blocks\.\d+|x_attn)\.norm1\.", r"\1.self_attn_norm."),
    (r"(attentions\.\d+|blocks\.\d+|x_attn)\.norm2\.", r"\1.cross_attn_norm."),
    (r"(attentions\.\d+|blocks\.\d+|x_attn)\.norm3\.", r"\1.ff_norm."),
    (r"\.attn1\.", ".self_attn."),
    (r"\.attn2\.", ".cross_attn."),
    (r"\.to_out\.0\.", ".to_out."),
    (r"\.ff\.net\.0\.proj\.", ".ff.proj_in."),
    (r"\.ff\.net\.2\.", ".ff.proj_out."),
    (r"^perceiver\.obs_norm\.", "perceiver.token_norm."),
    (r"^perceiver\.x_attn\.", "perceiver.cross_block."),
    (r"^perceiver\.blocks\.", "perceiver.self_blocks."),
    (r"^backbone\.", "noise_predictor."),
    (r"\.timestep_proj\.0\.", ".step_embedding.linear_in."),
    (r"\.timestep_proj\.2\.", ".step_embedding.linear_out."),
    (r"\.down_modules\.", ".down_blocks."),
    (r"\.mid_module\.", ".mid_block."),
    (r"\.up_modules\.", ".up_blocks."),
    (r"\.cond_proj\.", ".film."),
    (r"\.residual_conv\.", ".residual."),
    (r"\.(down|up)sampler\.conv\.", ".resample."),
)
_ENCODER = re.compile(r"^obs_encoders\.(?P<camera>\w+?)_obs\.(?P<rest>.+)$")
_LORA = re.compile(r"\.(lora_[AB])\.(?:default\.)?weight$")
BACKBONE_PREFIX = "encoder.backbone.base_model.model."
IMPORT_RECORD = "imported_from.json"  # in the policy folder: what it was imported from
# DINOv2's attention as transformers 4.x and 5.x name it: the official code ran 4.33, this project may run
# either, so a name is taken in whichever form the installed transformers builds.
_DINOV2_ATTENTION_NAMES = (
    (".attention.attention.query.", ".attention.q_proj."),
    (".attention.attention.key.", ".attention.k_proj."),
    (".attention.attention.value.", ".attention.v_proj."),
    (".attention.output.dense.", ".attention.o_proj."),
)


class OfficialCheckpointError(ValueError):
    """An official checkpoint or config that cannot be imported; the message names the file and key."""


def cage_arguments(config: Mapping[str, Any], backbone: str) -> dict[str, Any]:
    """`CAGE` init arguments equivalent to an official config (``configs/eval-cage.yaml`` style).

    Args:
        config: the parsed official YAML (``model``, ``dataset``, optionally ``denoising_steps``).
        backbone: the DINOv2 base (Hugging Face name or local folder) the encoder is built on.
    """
    model, dataset = _section(config, "model"), _section(config, "dataset")
    _expect(model, "name", "attn_unet", "the Attn-UNet (DP's FiLM UNet checkpoints are not supported)")
    _expect(model, "use_perceiver", True, "the causal observation perceiver")
    encoder = _section(model, "image_encoder")
    _expect(encoder, "pooled", False, "DINOv2's patch tokens (not the pooled variant)")
    _expect(encoder, "use_lora", True, "LoRA on a frozen DINOv2")
    lora = _section(encoder, "lora")
    cameras = tuple(ours for switch, ours, _ in OFFICIAL_CAMERAS if model.get(switch, False))
    if not cameras:
        raise OfficialCheckpointError("model.use_fixed and model.use_in_hand are both false: no camera")
    views = dataset.get("meta_data", {})
    for camera in cameras:
        if (count := views.get(f"{camera}_views", 1)) != 1:
            raise OfficialCheckpointError(
                f"dataset.meta_data.{camera}_views is {count}: one view per camera is supported"
            )
    representation = dataset.get("act_repr", "rel")
    if representation not in OFFICIAL_REPRESENTATIONS:
        raise OfficialCheckpointError(
            f"dataset.act_repr is {representation!r}; supported: {sorted(OFFICIAL_REPRESENTATIONS)}"
        )
    params, perceiver = _section(model, "params"), model.get("perceiver", {})
    obs_dim = int(model["obs_dim"])
    return dict(
        cameras=cameras,
        obs_horizon=int(dataset["obs_horizon"]),
        action_horizon=int(dataset["act_horizon"]),
        action_representation=OFFICIAL_REPRESENTATIONS[representation],
        image_size=224,
        resize_size=256,
        frame_resize="shorter_side",  # the official inference: Resize(256), CenterCrop(224)
        encoder="dinov2",
        backbone=backbone,
        backbone_overrides=None,
        token_dim=obs_dim,
        lora_rank=int(lora["r"]),
        lora_alpha=int(lora["alpha"]),
        lora_dropout=float(lora.get("dropout", 0.0)),
        perceiver_layers=int(perceiver.get("layers", 1)),
        perceiver_heads=OFFICIAL_PERCEIVER_HEADS,
        perceiver_dropout=float(perceiver.get("dropout", 0.0)),
        perceiver_attention_dropout=0.0,  # diffusers' `Attention` drops only after its output projection
        unet_down_dims=[int(d) for d in params["down_dims"]],
        unet_layers_per_block=int(params.get("layers_per_block", 1)),
        unet_kernel_size=int(params.get("conv_kernel_size", 3)),
        unet_heads=int(params.get("num_attn_heads", 8)),
        unet_step_embed_dim=obs_dim,  # the official Attn-UNet embeds the step at the token width
        proprio_prefix=bool(model.get("use_proprio", True)),
        num_inference_steps=int(config.get("denoising_steps", 16)),
    )


def official_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of an official checkpoint file (never unpickles objects)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    if path.suffix == ".safetensors":
        return load_file(str(path))
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise OfficialCheckpointError(f"{path}: not a state dict of tensors")
    return dict(state)


def official_name(key: str, cameras: tuple[str, ...], source: str) -> tuple[str, str | None]:
    """One official tensor name -> (our name, the camera whose copy of the frozen base it is, else None).

    Raises:
        OfficialCheckpointError: a tensor of a camera the config does not use, or of no known part.
    """
    match = _ENCODER.match(key)
    if match is None:
        return _rename(key), None
    camera, rest = match["camera"], match["rest"]
    if camera not in cameras:
        raise OfficialCheckpointError(f"{source}: tensor {key!r} of a camera the config does not use")
    if rest.startswith("linear."):
        return f"encoder.projections.{camera}.{rest.removeprefix('linear.')}", None
    if not rest.startswith("model.base_model.model."):
        raise OfficialCheckpointError(f"{source}: tensor {key!r} is not part of an official CAGE encoder")
    inner = rest.removeprefix("model.base_model.model.")
    if _LORA.search(inner):
        return BACKBONE_PREFIX + _LORA.sub(rf".\1.{camera}.weight", inner), None
    return BACKBONE_PREFIX + inner, camera


def map_state_dict(
    official: Mapping[str, torch.Tensor], cameras: tuple[str, ...], source: str
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Official tensors under this project's `CAGE` names.

    Returns:
        (mapped, base): the policy's tensors, and the frozen DINOv2 base found in the checkpoint (empty
        for an unmerged one); every camera's copy of the base must be identical.
    """
    mapped: dict[str, torch.Tensor] = {}
    base: dict[str, torch.Tensor] = {}
    base_camera: dict[str, str] = {}
    for key, value in official.items():
        name, camera = official_name(key, cameras, source)
        if camera is None:
            mapped[name] = value
        elif name in base and not torch.equal(base[name], value):
            raise OfficialCheckpointError(
                f"{source}: the {base_camera[name]} and {camera} cameras' frozen DINOv2 bases differ at "
                f"{key!r}; cage shares one base between cameras (only their LoRA and projections differ)"
            )
        else:
            base[name], base_camera[name] = value, camera
    return mapped, base


def adapter_state_dict(folder: Path, camera: str) -> dict[str, torch.Tensor]:
    """One camera's peft adapter folder (``<camera>_obs_encoder_lora/``) under our names."""
    path = folder / f"{camera}_obs_encoder_lora" / "adapter_model.safetensors"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing; an unmerged checkpoint has one adapter per camera")
    adapter = {}
    for key, value in load_file(str(path)).items():
        if not key.startswith("base_model.model.") or not _LORA.search(key):
            raise OfficialCheckpointError(f"{path}: tensor {key!r} is not a LoRA weight")
        inner = _LORA.sub(rf".\1.{camera}.weight", key.removeprefix("base_model.model."))
        adapter[BACKBONE_PREFIX + inner] = value
    return adapter


def import_official_cage(
    ckpt: str | Path,
    config: str | Path,
    out: str | Path,
    backbone: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Import an official CAGE checkpoint as a policy folder that ``cage evaluate`` and the API load.

    Args:
        ckpt: ``model.safetensors`` / ``model.bin`` (the full state dict), or an ``unmerged_ckpt/`` folder
            of ``merge_weight.py --unmerge`` (main weights plus ``<camera>_obs_encoder_lora/`` adapters).
        config: the official YAML the checkpoint was trained or evaluated with.
        out: the policy folder to write (written atomically; an existing one is an error).
        backbone: the frozen DINOv2 base: a Hugging Face name or local folder. Default: where the
            official code reads it, ``./weights/<model.image_encoder.name>``. The folder refers to it
            (a local folder by its absolute path) and does not copy it. For a full state dict, which
            holds the base, a size name ("vitl14") takes the checkpoint's base and saves it in the folder.
        overwrite: replace an existing ``out``.

    Returns:
        The policy folder.
    """
    ckpt, config_path, out = Path(ckpt), Path(config), Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; pass --overwrite true to replace it")
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path}: no such config file")
    options = yaml.safe_load(config_path.read_text())
    if not isinstance(options, Mapping):
        raise OfficialCheckpointError(f"{config_path}: not a YAML mapping")
    if backbone is None:
        try:
            name = _section(_section(options, "model"), "image_encoder").get("name")
        except OfficialCheckpointError as error:
            raise OfficialCheckpointError(f"{config_path}: {error}") from None
        backbone = str(Path("weights") / str(name))
        if not Path(backbone).is_dir():
            raise FileNotFoundError(
                f"{backbone}: no DINOv2 base where the official code reads it (model.image_encoder.name); "
                "pass --backbone NAME_OR_DIR"
            )
    if Path(backbone).is_dir():
        backbone = str(Path(backbone).resolve())
    try:
        arguments = cage_arguments(options, backbone)
    except KeyError as error:
        raise OfficialCheckpointError(f"{config_path}: missing field {error.args[0]!r}") from None
    except OfficialCheckpointError as error:
        raise OfficialCheckpointError(f"{config_path}: {error}") from None
    if ckpt.is_dir():
        weights = ckpt / "model.safetensors"
        official = official_state_dict(weights)
        mapped, base = map_state_dict(official, arguments["cameras"], str(weights))
        if base:
            raise OfficialCheckpointError(f"{weights}: holds encoder bases; an unmerged folder has none")
        for camera in arguments["cameras"]:
            mapped.update(adapter_state_dict(ckpt, camera))
        source = str(weights)
    else:
        mapped, base = map_state_dict(official_state_dict(ckpt), arguments["cameras"], str(ckpt))
        source = str(ckpt)
    policy = CAGE(**arguments)
    if not policy.encoder.pretrained and not base:
        raise OfficialCheckpointError(
            f"{source}: an unmerged checkpoint has no DINOv2 base, and --backbone {backbone!r} builds random "
            "weights; pass the pretrained base (a Hugging Face name or local folder)"
        )
    policy.action_codec.set_bounds(OFFICIAL_WORKSPACE_LOW, OFFICIAL_WORKSPACE_HIGH, OFFICIAL_WIDTH_MAX)
    _load(policy, mapped, base, source)
    provenance = {"ckpt": str(ckpt.resolve()), "config": str(config_path.resolve()), "backbone": backbone}
    return policy.save_pretrained(out, extra_files={IMPORT_RECORD: json.dumps(provenance, indent=2)})


def _load(policy: CAGE, mapped: dict[str, torch.Tensor], base: dict[str, torch.Tensor], source: str) -> None:
    """Copy the mapped tensors in; every tensor must land, every trainable one must be given."""
    own = policy.state_dict()
    mapped = {_as_installed(name, own): value for name, value in mapped.items()}
    base = {_as_installed(name, own): value for name, value in base.items()}
    unknown = sorted(set(mapped) - set(own))
    if unknown:
        raise OfficialCheckpointError(
            f"{source}: {len(unknown)} tensors have no place in the configured CAGE, e.g. {unknown[:3]} "
            "(a config that does not match the checkpoint?)"
        )
    for name, value in {**mapped, **base}.items():
        if tuple(value.shape) != tuple(own[name].shape):
            raise OfficialCheckpointError(
                f"{source}: {name} has shape {tuple(value.shape)} in the checkpoint, "
                f"{tuple(own[name].shape)} in the configured CAGE"
            )
    if policy.encoder.pretrained:  # referenced by the folder, not copied: it must be the checkpoint's
        for name, value in base.items():
            if not torch.equal(value.to(own[name].dtype), own[name]):
                raise OfficialCheckpointError(
                    f"{source}: the checkpoint's DINOv2 base differs from the --backbone's at {name}"
                )
    else:  # a size name ("vitl14"): the checkpoint's own base, saved with the folder
        mapped = {**base, **mapped}
    needed = {n for n, p in policy.named_parameters() if p.requires_grad}
    if not policy.encoder.pretrained:
        needed |= set(base) | {n for n in own if n.startswith(BACKBONE_PREFIX) and "lora_" not in n}
    missing = sorted(needed - set(mapped))
    if missing:
        raise OfficialCheckpointError(f"{source}: no tensor for {len(missing)} weights, e.g. {missing[:3]}")
    policy.load_state_dict({**own, **mapped})


def _as_installed(name: str, own: Mapping[str, Any]) -> str:
    """A DINOv2 tensor name in the installed transformers' naming (4.x or 5.x), where the other is given."""
    if name in own or not name.startswith(BACKBONE_PREFIX):
        return name
    for old, new in _DINOV2_ATTENTION_NAMES:
        for given, installed in ((old, new), (new, old)):
            if given in name and (candidate := name.replace(given, installed)) in own:
                return candidate
    return name


def _rename(key: str) -> str:
    for pattern, replacement in _RENAMES:
        key = re.sub(pattern, replacement, key)
    return key


def _section(config: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    value = config.get(key)
    if not isinstance(value, Mapping):
        raise OfficialCheckpointError(f"the official config has no '{key}' section")
    return value


def _expect(section: Mapping[str, Any], key: str, value: Any, what: str) -> None:
    if section.get(key, value) != value:
        raise OfficialCheckpointError(
            f"{key} is {section[key]!r}; cage imports {what} only ({key}: {value!r})"
        )
