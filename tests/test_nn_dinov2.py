"""DINOv2Encoder: one frozen base shared by all cameras, one trainable LoRA adapter per camera."""

from __future__ import annotations

import pytest
import torch
from peft.tuners.lora import LoraLayer
from transformers import Dinov2Config, Dinov2Model

from cage.nn.dinov2 import DINOv2Encoder, _qkv_module_names

CAMERAS = ("fixed", "in_hand")
TINY = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, image_size=56)
IMAGE_SIZE = 28  # 2 x 2 patches of 14


def tiny_encoder(**kwargs) -> DINOv2Encoder:
    torch.manual_seed(0)
    return DINOv2Encoder(CAMERAS, backbone="vits14", backbone_overrides=TINY, out_dim=16, **kwargs)


def random_images(batch: int = 2, steps: int = 3, cameras=CAMERAS) -> dict[str, torch.Tensor]:
    return {
        c: torch.randint(0, 256, (batch, steps, 3, IMAGE_SIZE, IMAGE_SIZE), dtype=torch.uint8)
        for c in cameras
    }


def randomize_lora_b(encoder: DINOv2Encoder, camera: str) -> None:
    # peft initializes lora_B to zero (the adapter starts as the identity); give it weight to test with.
    with torch.no_grad():
        for name, p in encoder.named_parameters():
            if f"lora_B.{camera}." in name:
                p.normal_(std=0.5)


def count(parameters) -> int:
    return sum(p.numel() for p in parameters)


def test_large_two_cameras_on_meta_counts_base_once_and_reads_nothing(monkeypatch: pytest.MonkeyPatch):
    def refuse(*args, **kwargs):
        raise AssertionError("nothing may be read or downloaded on the meta device")

    monkeypatch.setattr(Dinov2Model, "from_pretrained", refuse)
    monkeypatch.setattr(Dinov2Config, "from_pretrained", refuse)
    with torch.device("meta"):
        encoder = DINOv2Encoder(CAMERAS, backbone="facebook/dinov2-large")
    assert encoder.pretrained and encoder.backbone_config.hidden_size == 1024
    trainable = [p for p in encoder.parameters() if p.requires_grad]
    assert count(trainable) == 2 * (2_359_296 + 524_800)
    for camera in CAMERAS:
        lora = [p for name, p in encoder.named_parameters() if "lora_" in name and f".{camera}." in name]
        assert count(lora) == 2_359_296
        assert count(encoder.projections[camera].parameters()) == 524_800
    frozen = [p for p in encoder.parameters() if not p.requires_grad]
    assert count(frozen) == 304_368_640  # one base for both cameras
    assert sum(isinstance(m, Dinov2Model) for m in encoder.modules()) == 1
    assert sum(isinstance(m, LoraLayer) for m in encoder.modules()) == 72


def test_named_sizes_have_the_published_architecture():
    with torch.device("meta"):
        large = DINOv2Encoder(["cam"], backbone="vitl14")
        giant = DINOv2Encoder(["cam"], backbone="vitg14")
    assert not large.pretrained
    assert count(p for p in large.parameters() if not p.requires_grad) == 304_368_640
    config = giant.backbone_config
    assert (config.hidden_size, config.num_hidden_layers, config.num_attention_heads) == (1536, 40, 24)
    assert config.use_swiglu_ffn and config.patch_size == 14 and config.image_size == 518


def test_lora_targets_are_found_for_both_transformers_namings():
    def module_tree(paths: list[str]) -> torch.nn.Module:
        root = torch.nn.Module()
        for path in paths:
            parent = root
            for part in path.split(".")[:-1]:
                if not hasattr(parent, part):
                    parent.add_module(part, torch.nn.Module())
                parent = getattr(parent, part)
            parent.add_module(path.split(".")[-1], torch.nn.Linear(2, 2))
        return root

    v5 = ["encoder.layer.0.attention." + n for n in ("q_proj", "k_proj", "v_proj", "o_proj")] + ["mlp.fc1"]
    assert _qkv_module_names(module_tree(v5)) == v5[:3]
    v4 = ["encoder.layer.0.attention.attention." + n for n in ("query", "key", "value")]
    v4 += ["encoder.layer.0.attention.output.dense"]
    assert _qkv_module_names(module_tree(v4)) == v4[:3]
    with pytest.raises(ValueError, match="q_proj"):
        _qkv_module_names(module_tree(["encoder.layer.0.mlp.fc1"]))


def test_output_shape_and_token_count():
    encoder = tiny_encoder().eval()
    assert not encoder.pretrained
    with torch.no_grad():
        tokens = encoder(random_images())
    assert tokens.shape == (2, 2, 3, encoder.num_tokens(IMAGE_SIZE), 16) == (2, 2, 3, 4, 16)
    assert encoder.num_tokens(224) == 256


def test_only_lora_and_projections_train_and_every_camera_gets_gradients():
    encoder = tiny_encoder().train()
    for camera in CAMERAS:
        randomize_lora_b(encoder, camera)
    encoder(random_images()).square().mean().backward()
    named = dict(encoder.named_parameters())
    trainable = {name for name, p in named.items() if p.requires_grad}
    assert trainable == {name for name in named if "lora_" in name or name.startswith("projections.")}
    for camera in CAMERAS:
        adapter = [name for name in trainable if f".{camera}." in name and "lora_" in name]
        assert len(adapter) == 2 * 3 * TINY["num_hidden_layers"]  # A and B on q, k, v of every layer
        for name in adapter + [n for n in trainable if n.startswith(f"projections.{camera}.")]:
            assert named[name].grad is not None and named[name].grad.abs().sum() > 0, name
    assert all(p.grad is None for name, p in named.items() if name not in trainable)


def test_gradient_checkpointing_gives_the_same_loss_and_gradients_and_attention_is_sdpa():
    grads = []
    for checkpointing in (False, True):
        encoder = tiny_encoder(gradient_checkpointing=checkpointing, lora_dropout=0.0).train()
        for camera in CAMERAS:
            randomize_lora_b(encoder, camera)
        torch.manual_seed(1)
        encoder(random_images()).square().mean().backward()
        grads.append({n: p.grad.clone() for n, p in encoder.named_parameters() if p.requires_grad})
        assert encoder.backbone.get_base_model().is_gradient_checkpointing == checkpointing
        assert encoder.backbone_config._attn_implementation == "sdpa"
    assert grads[0].keys() == grads[1].keys()
    for name, grad in grads[0].items():
        assert torch.allclose(grad, grads[1][name], atol=1e-6), name


def test_a_trained_base_gets_gradients_from_every_camera_and_keeps_them_trainable():
    encoder = tiny_encoder(train_backbone=True).train()
    base_q = encoder.backbone.get_base_model().encoder.layer[0].attention.q_proj.base_layer.weight
    encoder(random_images()).square().mean().backward()
    assert all(p.requires_grad for p in encoder.parameters())  # switching adapters froze nothing
    assert base_q.grad is not None and base_q.grad.abs().sum() > 0


def test_one_base_serves_every_camera_and_adapters_differ():
    encoder = tiny_encoder().eval()
    # The same projection for both cameras, so that only the adapters can make their outputs differ.
    encoder.projections["in_hand"].load_state_dict(encoder.projections["fixed"].state_dict())
    base_q = encoder.backbone.get_base_model().encoder.layer[0].attention.q_proj.base_layer
    calls = []
    base_q.register_forward_hook(lambda module, args, out: calls.append(module.weight))
    same = random_images(cameras=["fixed"])["fixed"]
    images = {"fixed": same, "in_hand": same.clone()}
    with torch.no_grad():
        before = encoder(images)
        torch.testing.assert_close(before[:, 0], before[:, 1])  # both adapters start as the identity
        randomize_lora_b(encoder, "in_hand")
        after = encoder(images)
    # Both cameras ran through the very same frozen weight tensor, in eval mode in one call per forward.
    assert len(calls) == 2 and all(weight is calls[0] for weight in calls)
    torch.testing.assert_close(after[:, 0], before[:, 0])
    assert (after[:, 1] - before[:, 1]).abs().max() > 1e-3


def test_merged_adapters_match_the_lora_model():
    encoder = tiny_encoder()
    for camera in CAMERAS:
        randomize_lora_b(encoder, camera)
    encoder.eval()
    images = random_images()
    with torch.no_grad():
        expected = encoder(images)
        encoder.merge_adapters()
        merged = encoder(images)
    torch.testing.assert_close(merged, expected, atol=1e-5, rtol=1e-5)
    assert encoder.backbone is None and set(encoder.merged_backbones) == set(CAMERAS)
    models = list(encoder.merged_backbones.values())
    assert all(type(m) is Dinov2Model for m in models) and models[0] is not models[1]
    assert not any(isinstance(m, LoraLayer) for m in encoder.modules())
    assert not any(p.requires_grad for p in encoder.merged_backbones.parameters())


def test_from_pretrained_local_folder_round_trip(tmp_path):
    torch.manual_seed(1)
    saved = Dinov2Model(Dinov2Config(**TINY))
    saved.save_pretrained(tmp_path)
    encoder = DINOv2Encoder(CAMERAS, backbone=str(tmp_path), out_dim=16)
    assert encoder.pretrained
    base = encoder.backbone.get_base_model()
    loaded = {
        name.replace(".base_layer", ""): p for name, p in base.named_parameters() if "lora_" not in name
    }
    expected = dict(saved.named_parameters())
    assert loaded.keys() == expected.keys()
    for name, p in expected.items():
        torch.testing.assert_close(loaded[name], p, atol=0, rtol=0, msg=name)
    with pytest.raises(ValueError, match="backbone_overrides"):
        DINOv2Encoder(CAMERAS, backbone=str(tmp_path), backbone_overrides={"hidden_size": 32})


def test_bad_arguments_raise_with_the_value():
    with pytest.raises(ValueError, match="'fixed', 'fixed'"):
        DINOv2Encoder(["fixed", "fixed"], backbone="vits14", backbone_overrides=TINY)
    with pytest.raises(ValueError, match="'cam.left'"):
        DINOv2Encoder(["cam.left"], backbone="vits14", backbone_overrides=TINY)
    with pytest.raises(ValueError, match="hidden_sise"):
        DINOv2Encoder(CAMERAS, backbone="vits14", backbone_overrides={"hidden_sise": 32})
    with pytest.raises(ValueError, match="facebook/dinov2-large"):
        DINOv2Encoder(CAMERAS, backbone="facebook/dinov2-large", backbone_overrides=TINY)
    encoder = tiny_encoder()
    with pytest.raises(ValueError, match="image_size=30"):
        encoder.num_tokens(30)
    with pytest.raises(ValueError, match="in_hand"):
        encoder(random_images(cameras=["fixed"]))
    images = random_images()
    images["fixed"] = images["fixed"].float()
    with pytest.raises(ValueError, match="float32"):
        encoder(images)
