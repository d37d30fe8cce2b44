"""What makes a trained policy fast where it predicts, mixed into `DiffusionPolicy` (as Lightning composes
`LightningModule` of hook mixins): the frame-token cache, a compiled denoiser and bf16 weight copies.

Each holds something made from the weights, and is forgotten when they change (`load_state_dict`,
`train()`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, get_args

import torch

from cage.constants import InferencePrecision
from cage.policies.bf16_weights import Bf16Weights
from cage.policies.compiled import CompiledDenoiser
from cage.policies.frame_cache import FrameTokenCache


class InferenceSpeedups:
    """Deployment-time speed-ups of a `DiffusionPolicy` (which calls `init_speedups` in ``__init__``)."""

    token_cache: FrameTokenCache | None
    compiled_denoiser: CompiledDenoiser | None
    bf16_weights: Bf16Weights | None

    def init_speedups(self) -> None:
        """None of them until asked for; what is made from the weights is forgotten when they load."""
        self.token_cache = None  # set by `prepare_for_inference`
        self.compiled_denoiser = None  # set by `compile_denoiser`
        self.bf16_weights = None  # set by `set_inference_precision("bf16-mixed")`
        self.register_load_state_dict_post_hook(self._weights_changed)

    def prepare_for_inference(self) -> None:
        """Make the policy faster for deployment; it is not trained afterwards.

        A policy whose ``encoder`` encodes each frame on its own (``encode_frames``) keeps each frame's
        tokens from one prediction to the next (`image_tokens`).
        """
        if hasattr(getattr(self, "encoder", None), "encode_frames"):
            self.token_cache = FrameTokenCache()

    def compile_denoiser(self, mode: str | None = None, backend: str | Callable = "inductor") -> None:
        """From now on, `sample_actions` calls `predict_noise` compiled into one graph (`torch.compile`).

        At batch 1 on a GPU the denoising calls of a prediction are launch-bound: ``mode`` None picks
        "reduce-overhead" there (CUDA graphs; every step's inputs are ready before the loop, see
        `FixedCondition`) and torch's default mode elsewhere (on a CPU it gains nothing measurable). The
        graph is built at the first prediction, again for a new batch size or dtype. If compiling or the
        compiled call fails, that is warned about once and the denoiser runs eagerly from then on.
        """
        if mode is None and self.device.type == "cuda":
            mode = "reduce-overhead"
        self.compiled_denoiser = CompiledDenoiser(self.predict_noise, type(self).__name__, mode, backend)

    def set_inference_precision(self, precision: InferencePrecision) -> None:
        """Predict in float32 ("32-true") or under bf16 autocast ("bf16-mixed": native on GPUs from Ampere on
        and on CPUs with AVX-512 BF16 or AMX, emulated and slower on others). Inputs and the returned poses
        stay float32; the frame-token cache keeps tokens apart by precision. In bf16 the Linear and
        convolution weights run from bf16 copies made once (`Bf16Weights`: autocast's results, without
        casting every weight at every prediction); "32-true" frees them."""
        if precision not in get_args(InferencePrecision):
            raise ValueError(f"precision must be one of {get_args(InferencePrecision)}, got {precision!r}")
        self.bf16_weights = Bf16Weights(self) if precision == "bf16-mixed" else None

    @property
    def inference_precision(self) -> InferencePrecision:
        """What `set_inference_precision` set ("32-true" until then)."""
        return "32-true" if self.bf16_weights is None else "bf16-mixed"

    @contextmanager
    def precision_region(self) -> Iterator[None]:
        """What `predict_action` runs its networks under: in bf16, autocast with the weight copies swapped
        in; in float32 nothing of its own (the caller's autocast, if any, applies)."""
        if self.bf16_weights is None:
            yield
            return
        with torch.autocast(self.device.type, dtype=torch.bfloat16), self.bf16_weights.swapped_in():
            yield

    def reset(self) -> None:
        """Forget the frames of earlier predictions (at the start of an episode)."""
        if self.token_cache is not None:
            self.token_cache.clear()

    def train(self, mode: bool = True) -> Any:
        """`nn.Module.train`; in training mode the weights change, so what was made from them is forgotten."""
        super().train(mode)  # nn.Module's: the policy lists this mixin before LightningModule
        if mode:
            self._weights_changed()
        return self

    def _weights_changed(self, *_: Any) -> None:
        """Forget the frame tokens and bf16 copies made from the weights (remade at the next prediction): on
        `load_state_dict` (its post-hook) and `train()`. Other writes (through ``.data``, as Lightning's
        WeightAveraging swaps) go unnoticed: call `reset` and `set_inference_precision` again after them."""
        self.reset()
        if self.bf16_weights is not None:
            self.bf16_weights.invalidate()

    def image_tokens(self, images: dict[str, torch.Tensor]) -> torch.Tensor:
        """camera -> uint8 (B, T_o, 3, S, S) frames -> (B, N_cam, T_o, L, D) tokens of ``self.encoder``.

        After `prepare_for_inference`, in eval mode without autograd, through the token cache: only frames
        that the previous prediction did not see are encoded.
        """
        if self.token_cache is None or self.training or torch.is_grad_enabled():
            return self.encoder(images)
        return self.token_cache.tokens(self.encoder, images)
