"""DINOv2 image encoder (paper, "Visual Foundation Model as Image Encoder") with per-camera LoRA.

The official code deep-copies the whole DINOv2-L (304 M parameters) per camera and gives each copy its
own LoRA. Here the cameras share one frozen base and differ only by their peft adapter (2.4 M
parameters each) and their output projection; the trainable parameters are the same.
"""

from __future__ import annotations

import copy
import inspect
from collections.abc import Callable, Sequence
from typing import Any

import torch
from einops import rearrange
from peft import LoraConfig, PeftModel, get_peft_model
from torch import nn
from torch.utils.checkpoint import checkpoint
from transformers import Dinov2Config, Dinov2Model

from cage.constants import IMAGENET_MEAN, IMAGENET_STD

# Published hyper-parameters of the DINOv2 ViTs (Oquab et al. 2023; the facebook/dinov2-* configs).
_COMMON_CONFIG = dict(patch_size=14, image_size=518, mlp_ratio=4, layerscale_value=1.0)
DINOV2_SIZES: dict[str, dict[str, Any]] = {
    "vits14": dict(hidden_size=384, num_hidden_layers=12, num_attention_heads=6),
    "vitb14": dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12),
    "vitl14": dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16),
    "vitg14": dict(hidden_size=1536, num_hidden_layers=40, num_attention_heads=24, use_swiglu_ffn=True),
}
# Hub names whose architecture is known offline (weights still come from the hub).
_HUB_SIZES = {
    "facebook/dinov2-small": "vits14",
    "facebook/dinov2-base": "vitb14",
    "facebook/dinov2-large": "vitl14",
    "facebook/dinov2-giant": "vitg14",
}
# Fused attention (torch's scaled_dot_product_attention), whatever transformers' default of the day.
ATTENTION = "sdpa"
# LoRA goes on the q/k/v projections of every attention; transformers 5.x and 4.x name them differently.
_QKV_NAMES = (("q_proj", "k_proj", "v_proj"), ("query", "key", "value"))


def _named_config(size: str, overrides: dict[str, Any]) -> Dinov2Config:
    known = set(inspect.signature(Dinov2Config.__init__).parameters)
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"backbone_overrides has keys Dinov2Config does not know: {unknown}")
    return Dinov2Config(
        **{**_COMMON_CONFIG, **DINOV2_SIZES[size], **overrides}, attn_implementation=ATTENTION
    )


def _qkv_module_names(model: nn.Module) -> list[str]:
    """Full names of the attention q/k/v Linear layers, found by inspecting the model."""
    linears = [name for name, module in model.named_modules() if isinstance(module, nn.Linear)]
    for leaves in _QKV_NAMES:
        found = [n for n in linears if n.rsplit(".", 1)[-1] in leaves and "attention" in n]
        if found:
            return found
    raise ValueError(f"no attention q/k/v projections named {_QKV_NAMES} in {type(model).__name__}")


class DINOv2Encoder(nn.Module):
    """Per-camera DINOv2 patch tokens, projected to ``out_dim``.

    One frozen `Dinov2Model` is shared by all cameras; each camera has its own peft LoRA adapter (named
    after the camera) on the q/k/v projections and its own Linear(hidden -> out_dim). The CLS token is
    dropped, as in the official non-pooled wrapper.

    Args:
        cameras: Camera names, in the order of the output's camera axis. They name the adapters, so
            they may not contain "." (nor be a substring of "lora_", which peft reserves).
        backbone: A Hugging Face name or local folder (weights through ``Dinov2Model.from_pretrained``),
            or a named size "vits14", "vitb14", "vitl14", "vitg14" (random weights, published
            architecture). The architecture of "facebook/dinov2-{small,base,large,giant}" is known
            offline, so under ``torch.device("meta")`` they are built without reading anything.
        backbone_overrides: `Dinov2Config` fields to change, for named sizes only (e.g. a tiny
            ``{"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2}`` for tests).
        out_dim: Width of the output tokens (512 in CAGE).
        lora_rank: LoRA rank r (16 in CAGE).
        lora_alpha: LoRA alpha (16 in CAGE; with rsLoRA the scale is alpha / sqrt(r) = 4).
        lora_dropout: Dropout on the LoRA input (0.1 in CAGE).
        use_rslora: Rank-stabilized scaling alpha / sqrt(r) instead of alpha / r.
        train_backbone: Train the shared base too (CAGE freezes it). For a random-init base, which has
            no pretrained features to keep (the CPU presets: no weights can be downloaded there).
        gradient_checkpointing: Recompute each ViT layer's activations in the backward pass instead of
            keeping them (training memory for time; the outputs and gradients are the same).
    """

    def __init__(
        self,
        cameras: Sequence[str],
        backbone: str = "facebook/dinov2-large",
        backbone_overrides: dict[str, Any] | None = None,
        out_dim: int = 512,
        lora_rank: int = 16,
        lora_alpha: int = 16,
        lora_dropout: float = 0.1,
        use_rslora: bool = True,
        train_backbone: bool = False,
        gradient_checkpointing: bool = False,
    ):
        super().__init__()
        cameras = tuple(cameras)
        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be non-empty and unique, got {cameras=}")
        for camera in cameras:
            if not isinstance(camera, str) or not camera or "." in camera or camera in "lora_":
                raise ValueError(
                    f"camera names must be strings without '.', not inside 'lora_', got {camera!r}"
                )
        if out_dim <= 0 or lora_rank <= 0:
            raise ValueError(f"out_dim and lora_rank must be positive, got {out_dim=}, {lora_rank=}")
        self.cameras = cameras

        base, self.pretrained = self._build_base(backbone, backbone_overrides)
        self.backbone_config: Dinov2Config = base.config
        base.requires_grad_(False)
        if gradient_checkpointing:
            enable = (
                getattr(base, "activation_checkpointing_enable", None) or base.gradient_checkpointing_enable
            )
            enable()
            for layer in base.modules():  # transformers' hook for the checkpoint function of each layer
                if getattr(layer, "gradient_checkpointing", False):
                    layer._gradient_checkpointing_func = self._checkpoint

        lora = LoraConfig(
            r=lora_rank,
            lora_alpha=lora_alpha,
            lora_dropout=lora_dropout,
            bias="none",
            use_rslora=use_rslora,
            target_modules=_qkv_module_names(base),
        )
        self.backbone: PeftModel | None = get_peft_model(base, lora, adapter_name=cameras[0])
        for camera in cameras[1:]:
            self.backbone.add_adapter(camera, lora)
        # peft leaves only the active adapter trainable; every camera's adapter must be.
        for parameter in self._lora_parameters():
            parameter.requires_grad_(True)
        if train_backbone:
            # The shared base learns too (one copy, every camera's gradients); LoRA stays per camera.
            self.backbone.requires_grad_(True)
        # Filled by merge_adapters(): one plain Dinov2Model per camera, LoRA merged into its weights.
        self.merged_backbones: nn.ModuleDict | None = None

        hidden = self.backbone_config.hidden_size
        self.projections = nn.ModuleDict({camera: nn.Linear(hidden, out_dim) for camera in cameras})
        mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32)
        std = torch.tensor(IMAGENET_STD, dtype=torch.float32)
        self.register_buffer("image_mean", rearrange(mean, "c -> 1 c 1 1"), persistent=False)
        self.register_buffer("image_std", rearrange(std, "c -> 1 c 1 1"), persistent=False)

    @staticmethod
    def _build_base(backbone: str, overrides: dict[str, Any] | None) -> tuple[Dinov2Model, bool]:
        """The frozen base and whether it was loaded from a name/path (so an export can reference it)."""
        if backbone in DINOV2_SIZES:
            return Dinov2Model(_named_config(backbone, overrides or {})), False
        if overrides:
            raise ValueError(
                f"backbone_overrides apply to the named sizes {sorted(DINOV2_SIZES)} only, "
                f"not to the pretrained {backbone=}"
            )
        if torch.empty(0).device.type == "meta":
            # Building on the meta device (e.g. to count parameters): no weights are read. The known
            # hub names need nothing at all; anything else needs its config.json (folder or hub).
            if backbone in _HUB_SIZES:
                config = _named_config(_HUB_SIZES[backbone], {})
            else:
                config = Dinov2Config.from_pretrained(backbone, attn_implementation=ATTENTION)
            return Dinov2Model(config), True
        # transformers 5 loads in the checkpoint's dtype by default; keep the base in float32 like the
        # LoRA weights (use autocast for bf16).
        return Dinov2Model.from_pretrained(backbone, attn_implementation=ATTENTION).float(), True

    def num_tokens(self, image_size: int) -> int:
        """Number of patch tokens L of one square ``image_size`` frame ((S / 14) ** 2, 256 at 224)."""
        patch = self.backbone_config.patch_size
        if image_size <= 0 or image_size % patch:
            raise ValueError(f"image_size must be a positive multiple of {patch=}, got {image_size=}")
        return (image_size // patch) ** 2

    def _lora_parameters(self) -> list[nn.Parameter]:
        return [p for name, p in self.backbone.named_parameters() if "lora_" in name]

    def _activate_adapter(self, camera: str) -> None:
        if self.backbone.active_adapter == camera:
            return
        # peft's set_adapter makes the activated adapter trainable and sets requires_grad=False on every
        # other adapter. Switching cameras mid-forward would then freeze the adapters already used, and
        # autograd drops gradients of leaves that no longer require grad at backward time: only the last
        # camera would train. Restore every parameter's flag right after switching (a trained base too).
        flags = [(p, p.requires_grad) for p in self.backbone.parameters()]
        self.backbone.set_adapter(camera)
        for parameter, requires_grad in flags:
            parameter.requires_grad_(requires_grad)

    def _checkpoint(self, layer: Callable[..., Any], *args: Any) -> Any:
        """One ViT layer under torch's (non-reentrant) checkpoint, recomputed in the backward pass through
        the adapter it ran with: by then the other cameras' forward passes have switched it."""
        camera = self.backbone.active_adapter if self.backbone is not None else None

        def run(*inputs: Any) -> Any:
            if camera is not None:
                self._activate_adapter(camera)
            return layer(*inputs)

        return checkpoint(run, *args, use_reentrant=False)

    def _encode(self, camera: str, pixels: torch.Tensor) -> torch.Tensor:
        """(F, 3, S, S) normalized frames -> (F, L, hidden) patch tokens through ``camera``'s adapter."""
        if self.merged_backbones is not None:
            model = self.merged_backbones[camera]
        else:
            self._activate_adapter(camera)
            model = self.backbone
        return model(pixel_values=pixels).last_hidden_state[:, 1:]  # drop CLS

    def forward(self, images: dict[str, torch.Tensor]) -> torch.Tensor:
        """Encode every camera's frames.

        Args:
            images: camera -> uint8 (B, T, 3, S, S) RGB frames, S a multiple of 14; every camera of
                ``self.cameras`` must be present with the same (B, T, S).

        Returns:
            (B, N_cam, T, L, out_dim) tokens, cameras in the order of ``self.cameras``, L = (S / 14) ** 2.
        """
        missing = [camera for camera in self.cameras if camera not in images]
        if missing:
            raise ValueError(f"images lacks cameras {missing}; it has {sorted(images)}")
        shapes = {camera: tuple(images[camera].shape) for camera in self.cameras}
        first = shapes[self.cameras[0]]
        if len(first) != 5 or first[2] != 3 or any(shape != first for shape in shapes.values()):
            raise ValueError(f"images must all be (B, T, 3, S, S) of the same shape, got {shapes}")
        for camera in self.cameras:
            if images[camera].dtype != torch.uint8:
                raise ValueError(f"images[{camera!r}] must be uint8, got {images[camera].dtype}")

        frames = {camera: rearrange(images[camera], "b t c h w -> (b t) c h w") for camera in self.cameras}
        tokens = self.encode_frames(frames)
        return torch.stack(
            [rearrange(tokens[camera], "(b t) l d -> b t l d", b=first[0]) for camera in self.cameras], dim=1
        )  # (b, n, t, l, d)

    def encode_frames(self, frames: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """camera -> uint8 (F, 3, S, S) frames, any of the cameras -> camera -> (F, L, out_dim) tokens.

        All frames of one camera go through the backbone in one call; in eval mode with the LoRA unmerged,
        all cameras' frames go in one call (peft's mixed-adapter batch: each frame through its camera's
        adapter on the one shared base).
        """
        pixels = {
            camera: (f.to(self.image_mean.dtype) / 255.0 - self.image_mean) / self.image_std
            for camera, f in frames.items()
        }
        if self.merged_backbones is None and not self.training and len(pixels) > 1:
            adapters = [camera for camera, p in pixels.items() for _ in range(len(p))]
            patches = self.backbone(pixel_values=torch.cat(list(pixels.values())), adapter_names=adapters)
            hidden = patches.last_hidden_state[:, 1:].split([len(p) for p in pixels.values()])  # drop CLS
            return {camera: self.projections[camera](h) for camera, h in zip(pixels, hidden, strict=True)}
        return {camera: self.projections[camera](self._encode(camera, p)) for camera, p in pixels.items()}

    @torch.no_grad()
    def merge_adapters(self) -> None:
        """Merge each camera's LoRA into its own plain `Dinov2Model`, for inference.

        Afterwards the forward pass runs one unmodified Dinov2Model per camera (no LoRA branch, so it is
        as fast as the bare backbone), with the same outputs. The price is memory: N_cam full copies of
        the base instead of one shared base (about 1.2 GB each in float32 for DINOv2-L), and the LoRA
        weights are gone, so training cannot resume from a merged encoder. The state dict keys change
        from ``backbone.*`` to ``merged_backbones.<camera>.*``.
        """
        if self.merged_backbones is not None:
            return
        merged = {}
        for i, camera in enumerate(self.cameras):
            # The last camera reuses the shared model itself: N_cam copies at most, never N_cam + 1.
            lora_model = self.backbone if i == len(self.cameras) - 1 else copy.deepcopy(self.backbone)
            merged[camera] = lora_model.merge_and_unload(adapter_names=[camera]).requires_grad_(False)
        self.backbone = None
        self.merged_backbones = nn.ModuleDict(merged)
