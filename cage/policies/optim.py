"""The policies' optimizer parameter groups: weight decay by a rule, the encoder at its own rate."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Literal

from torch import nn

# Which parameters get weight decay. "matrices": the weight matrices of `DECAYED_MODULES` (minGPT's rule,
# this code's default); "all": every trainable parameter, as the official CAGE code's `get_optim_groups`
# (its CAGE and its DP baseline alike).
WeightDecayRule = Literal["matrices", "all"]

# Modules whose weight matrices get weight decay under "matrices": everything else, biases, norms,
# embeddings and parameters held directly (positional embeddings, latents, tokens), gets none. By type,
# never by name: a Linear of the diffusion-step MLP is a weight like any other.
DECAYED_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d)


def decays(module: nn.Module, name: str) -> bool:
    """Whether parameter ``name`` held directly by ``module`` gets weight decay under "matrices"."""
    if isinstance(module, nn.MultiheadAttention):
        return name in ("in_proj_weight", "q_proj_weight", "k_proj_weight", "v_proj_weight")
    return isinstance(module, DECAYED_MODULES) and name == "weight"


def parameter_groups(
    model: nn.Module,
    encoder_parameters: Iterable[nn.Parameter],
    lr: float,
    weight_decay: float,
    encoder_lr_ratio: float,
    rule: WeightDecayRule = "matrices",
) -> list[dict[str, Any]]:
    """AdamW groups of ``model``'s trainable parameters: (encoder or not) x (decayed or not).

    Args:
        model: the policy.
        encoder_parameters: those trained at ``lr * encoder_lr_ratio`` (the image encoder's).
        lr: the learning rate of the rest.
        weight_decay: the decay of the parameters that ``rule`` decays; the others get none.
        encoder_lr_ratio: the encoder's learning rate relative to ``lr``.
        rule: "matrices" (the weight matrices, `decays`) or "all" (`WeightDecayRule`).
    """
    encoder_ids = {id(p) for p in encoder_parameters}
    groups: dict[tuple[bool, bool], list[nn.Parameter]] = {}
    for module in model.modules():
        for name, param in module.named_parameters(recurse=False):
            if not param.requires_grad:
                continue
            no_decay = rule == "matrices" and not decays(module, name)
            groups.setdefault((id(param) in encoder_ids, no_decay), []).append(param)
    return [
        {
            "params": params,
            "lr": lr * (encoder_lr_ratio if is_encoder else 1.0),
            "weight_decay": 0.0 if no_decay else weight_decay,
        }
        for (is_encoder, no_decay), params in sorted(groups.items())
    ]
