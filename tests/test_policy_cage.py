"""The CAGE policy: what trains, what the loss and the sampler see, export round trips."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from transformers import Dinov2Config, Dinov2Model

from cage import constants as K
from cage.data.actions import matrix_to_pose10
from cage.policies import CAGE, DiffusionPolicy
from tests.conftest import assert_same_bounds

TINY_BACKBONE = {"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "image_size": 28}


def tiny_cage(cls: type[CAGE] = CAGE, **overrides) -> CAGE:
    kwargs = dict(
        image_size=28,
        resize_size=32,
        backbone="vits14",
        backbone_overrides=TINY_BACKBONE,
        token_dim=32,
        lora_rank=4,
        lora_alpha=4,
        perceiver_layers=1,
        perceiver_heads=2,
        unet_down_dims=(16, 32, 64),
        unet_heads=2,
        unet_step_embed_dim=32,
        num_inference_steps=4,
    )
    kwargs.update(overrides)
    return cls(**kwargs)


def batch_for(policy: CAGE, batch_size: int = 2) -> dict:
    s, t_o = policy.image_size, policy.obs_horizon
    reference = torch.eye(4).expand(batch_size, 4, 4).clone()
    reference[:, :3, 3] = torch.tensor([0.5, 0.0, 0.2])
    return {
        K.IMAGES: {
            c: torch.randint(0, 255, (batch_size, t_o, 3, s, s), dtype=torch.uint8) for c in policy.cameras
        },
        K.PROPRIO: torch.randn(batch_size, t_o, 10) * 0.1,
        K.ACTION: torch.randn(batch_size, policy.action_horizon, 10).clamp(-1, 1),
        K.REFERENCE_POSE: reference,
    }


def test_only_lora_projections_embeddings_perceiver_and_unet_train() -> None:
    policy = tiny_cage()
    for name, param in policy.named_parameters():
        trainable = (
            "lora_" in name
            or name.startswith(("encoder.projections", "perceiver.", "noise_predictor."))
            or name in ("obs_time_embedding", "camera_embedding")
        )
        assert param.requires_grad == trainable, name


def test_loss_backpropagates_to_every_trainable_part() -> None:
    torch.manual_seed(0)
    policy = tiny_cage()
    loss = policy.compute_loss(batch_for(policy))
    loss.backward()
    assert torch.isfinite(loss)
    for name, param in policy.named_parameters():
        if param.requires_grad and "lora_A" not in name:  # lora_A gets a gradient once lora_B != 0
            assert param.grad is not None, f"no gradient for {name}"


def test_sampling_and_predict_action_shapes() -> None:
    policy = tiny_cage().eval()
    batch = batch_for(policy)
    sampled = policy.sample_actions(batch)
    assert sampled.shape == (2, policy.action_horizon, 10)
    pose = matrix_to_pose10(batch[K.REFERENCE_POSE], torch.full((2,), 0.05))
    raw = torch.randint(0, 255, (2, policy.obs_horizon, 48, 64, 3), dtype=torch.uint8)
    obs = {
        K.IMAGES: {c: raw for c in policy.cameras},
        K.PROPRIO: pose[:, None].expand(2, policy.obs_horizon, 10),
    }
    actions = policy.predict_action(obs)
    assert actions.shape == (2, policy.action_horizon, 10)
    with pytest.raises(KeyError, match="in_hand"):
        policy.predict_action({K.IMAGES: {"fixed": raw}, K.PROPRIO: obs[K.PROPRIO]})


def test_export_round_trip_gives_the_same_actions(tmp_path: Path) -> None:
    torch.manual_seed(0)
    policy = tiny_cage().eval()
    policy.action_codec.set_bounds([0.1, -0.3, 0.0], [0.7, 0.3, 0.4], 0.09, reach=0.2)
    policy.save_pretrained(tmp_path / "policy")
    loaded = DiffusionPolicy.from_pretrained(tmp_path / "policy")  # merges LoRA for inference
    assert isinstance(loaded, CAGE)
    assert_same_bounds(loaded.action_codec.bounds(), policy.action_codec.bounds())
    batch = batch_for(policy)
    torch.manual_seed(1)
    expected = policy.sample_actions(batch)
    torch.manual_seed(1)
    assert torch.allclose(loaded.sample_actions(batch), expected, atol=1e-4)


def test_pretrained_base_is_referenced_not_copied(tmp_path: Path) -> None:
    """With a backbone loaded from a folder, the export holds only the trainable weights and reloads."""
    base = Dinov2Model(Dinov2Config(**TINY_BACKBONE, intermediate_size=64))
    base.save_pretrained(tmp_path / "dinov2")
    policy = tiny_cage(backbone=str(tmp_path / "dinov2"), backbone_overrides=None).eval()
    policy.save_pretrained(tmp_path / "policy")
    saved = load_file(str(tmp_path / "policy" / "model.safetensors"))
    assert not policy.referenced_state_keys() & set(saved)
    assert all(not k.startswith("encoder.") or "lora_" in k or "projections" in k for k in saved)
    loaded = DiffusionPolicy.from_pretrained(tmp_path / "policy", inference=False)
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_bad_export_folder_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="config.json"):
        DiffusionPolicy.from_pretrained(tmp_path)


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ("{not json", r"config\.json: not JSON"),
        ('{"init_args": {}}', r"config\.json: needs 'class_path'"),
        ('{"class_path": "cage.policies.CAGE", "init_args": [1]}', r"config\.json: 'init_args' must be"),
        (
            '{"class_path": "cage.policies.CAGE", "init_args": {"nonexistent_arg": 1}}',
            r"config\.json: init_args: .*unexpected keyword argument 'nonexistent_arg'",
        ),
    ],
)
def test_damaged_policy_config_names_the_file_and_field(tmp_path: Path, config: str, message: str) -> None:
    (tmp_path / "config.json").write_text(config)
    with pytest.raises((ValueError, TypeError), match=message):
        DiffusionPolicy.from_pretrained(tmp_path)


def test_folder_with_another_normalization_is_refused(tmp_path: Path) -> None:
    """A normalizer.json without the relative scale (older exports) or disagreeing with it is an error."""
    tiny_cage().save_pretrained(tmp_path / "policy")
    path = tmp_path / "policy" / "normalizer.json"
    normalizer = json.loads(path.read_text())
    path.write_text(json.dumps({**normalizer, "xyz_scale": [2 * v for v in normalizer["xyz_scale"]]}))
    with pytest.raises(ValueError, match=r"normalizer.json: field 'xyz_scale'"):
        DiffusionPolicy.from_pretrained(tmp_path / "policy")
    path.write_text(json.dumps({k: v for k, v in normalizer.items() if k != "xyz_scale"}))
    with pytest.raises(ValueError, match=r"normalizer.json: no field 'xyz_scale'"):
        DiffusionPolicy.from_pretrained(tmp_path / "policy")


def test_damaged_files_of_a_policy_folder_are_one_error_naming_the_file(tmp_path: Path) -> None:
    tiny_cage().save_pretrained(tmp_path / "policy")
    path = tmp_path / "policy" / "normalizer.json"
    normalizer = json.loads(path.read_text())
    # The box that clips commands in deployment comes from this file: it must be the weights' box.
    path.write_text(json.dumps({**normalizer, "workspace_high": [1.0, 1.0, 1.0]}))
    with pytest.raises(
        ValueError, match=r"normalizer.json: field 'workspace_high' is \[1.0, 1.0, 1.0\], but"
    ):
        DiffusionPolicy.from_pretrained(tmp_path / "policy")
    path.write_text(json.dumps(normalizer))
    for name in ("normalizer.json", "manifest.json", "model.safetensors"):
        damaged = tmp_path / "policy" / name
        original = damaged.read_bytes() if damaged.is_file() else None
        damaged.write_bytes(b"{trunc")
        message = "cannot read the weights" if name.endswith("safetensors") else "not JSON"
        with pytest.raises(ValueError, match=rf"policy/{name}: {message}"):
            DiffusionPolicy.from_pretrained(tmp_path / "policy")
        if original is None:
            damaged.unlink()
        else:
            damaged.write_bytes(original)
    assert DiffusionPolicy.from_pretrained(tmp_path / "policy") is not None


def test_folder_from_before_the_reach_is_refused(tmp_path: Path) -> None:
    """Weights without ``action_codec.reach`` were exported when relative xyz was scaled per box axis."""
    tiny_cage().save_pretrained(tmp_path / "policy")
    weights = tmp_path / "policy" / "model.safetensors"
    save_file({k: v for k, v in load_file(str(weights)).items() if k != "action_codec.reach"}, str(weights))
    with pytest.raises(ValueError, match=r"model.safetensors: no 'action_codec.reach': exported by an older"):
        DiffusionPolicy.from_pretrained(tmp_path / "policy")


def test_folder_with_one_reach_for_every_axis_loads_as_the_same_normalization(tmp_path: Path) -> None:
    """Folders exported before the per-axis reach hold one scalar for all three axes."""
    torch.manual_seed(0)
    policy = tiny_cage().eval()
    policy.action_codec.set_bounds([0.1, -0.3, 0.0], [0.7, 0.3, 0.4], 0.09, reach=0.2)
    policy.save_pretrained(tmp_path / "policy")
    weights, normalizer = tmp_path / "policy" / "model.safetensors", tmp_path / "policy" / "normalizer.json"
    save_file({**load_file(str(weights)), "action_codec.reach": torch.tensor(0.2)}, str(weights))
    normalizer.write_text(json.dumps({**json.loads(normalizer.read_text()), "reach": 0.2}))
    loaded = DiffusionPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.action_codec.reach.tolist() == pytest.approx([0.2] * 3)
    batch = batch_for(policy)
    torch.manual_seed(1)
    expected = policy.action_codec.decode(policy.sample_actions(batch), torch.eye(4))
    torch.manual_seed(1)
    assert torch.allclose(
        loaded.action_codec.decode(loaded.sample_actions(batch), torch.eye(4)), expected, atol=1e-4
    )


def test_weight_decay_goes_to_weight_matrices_by_module_type_not_by_name() -> None:
    from types import SimpleNamespace

    policy = tiny_cage(train_backbone=True)
    # all configure_optimizers reads of the trainer
    policy._trainer = SimpleNamespace(estimated_stepping_batches=10, precision="32-true")
    optimizer = policy.configure_optimizers()["optimizer"]
    decay = {id(p): group["weight_decay"] > 0 for group in optimizer.param_groups for p in group["params"]}
    params = dict(policy.named_parameters())
    patch = "encoder.backbone.base_model.model.embeddings.patch_embeddings.projection"
    # "embedding" in the name, but Linear / Conv2d weights: decayed (the old substring rule exempted them).
    for name in ("noise_predictor.step_embedding.linear_in.weight", f"{patch}.weight"):
        assert decay[id(params[name])], name
    for name in (
        f"{patch}.bias",
        "encoder.backbone.base_model.model.embeddings.position_embeddings",
        "encoder.backbone.base_model.model.embeddings.cls_token",
        "perceiver.latents",
        "obs_time_embedding",
        "camera_embedding",
    ):
        assert not decay[id(params[name])], name
    norms = [n for n, m in policy.named_modules() if isinstance(m, (torch.nn.LayerNorm, torch.nn.GroupNorm))]
    assert norms and not any(decay[id(params[f"{n}.weight"])] for n in norms if f"{n}.weight" in params)
    assert len(decay) == sum(p.requires_grad for p in policy.parameters())  # every trainable one, once


def test_weight_decay_rule_all_decays_every_trainable_parameter_as_the_official_code() -> None:
    """The rule "all" groups as the official `get_optim_groups` (the encoder and the rest, both decayed);
    "matrices" (the default) decays a part of them, never the biases or the latents."""
    from types import SimpleNamespace

    decayed = {}
    for rule in ("matrices", "all"):
        policy = tiny_cage(weight_decay=0.05, weight_decay_rule=rule, encoder_lr_ratio=0.1)
        policy._trainer = SimpleNamespace(estimated_stepping_batches=10, precision="32-true")
        groups = policy.configure_optimizers()["optimizer"].param_groups
        names = {id(p): n for n, p in policy.named_parameters()}
        decayed[rule] = {names[id(p)] for g in groups if g["weight_decay"] == 0.05 for p in g["params"]}
        trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
        assert {names[id(p)] for g in groups for p in g["params"]} == trainable
        encoder = {f"encoder.{n}" for n, p in policy.encoder.named_parameters() if p.requires_grad}
        slow = {names[id(p)] for g in groups if g["initial_lr"] == pytest.approx(1e-5) for p in g["params"]}
        assert slow == encoder  # at lr * encoder_lr_ratio
    assert len(groups) == 2 and decayed["all"] == trainable
    assert decayed["matrices"] < trainable
    assert not {"perceiver.latents", "noise_predictor.conv_in.bias"} & decayed["matrices"]
    with pytest.raises(ValueError, match="weight_decay_rule must be one of"):
        tiny_cage(weight_decay_rule="everything")


def test_weight_decay_rule_round_trips_through_the_policy_folder(tmp_path: Path) -> None:
    policy = tiny_cage(weight_decay_rule="all")
    assert policy.hparams["weight_decay_rule"] == "all"
    folder = policy.save_pretrained(tmp_path / "policy")
    assert DiffusionPolicy.from_pretrained(folder, inference=False).weight_decay_rule == "all"
    config = json.loads((folder / "config.json").read_text())
    del config["init_args"]["weight_decay_rule"]  # a folder from before the option
    (folder / "config.json").write_text(json.dumps(config))
    assert DiffusionPolicy.from_pretrained(folder, inference=False).weight_decay_rule == "matrices"


def test_adamw_is_fused_only_where_lightning_can_clip_its_gradients() -> None:
    """Lightning's mixed-precision plugin raises on gradient clipping with a fused optimizer (it unscales
    inside its step): the paper-size bf16-mixed fit with gradient_clip_val must keep the unfused AdamW."""
    from types import SimpleNamespace

    from lightning.fabric.plugins.precision.amp import _optimizer_handles_unscaling

    policy = tiny_cage()
    for precision, fused in (("32-true", True), ("bf16-mixed", False), ("16-mixed", False)):
        policy._trainer = SimpleNamespace(estimated_stepping_batches=10, precision=precision)
        optimizer = policy.configure_optimizers()["optimizer"]
        assert bool(optimizer.defaults["fused"]) is fused, precision
        assert _optimizer_handles_unscaling(optimizer) is fused, precision
