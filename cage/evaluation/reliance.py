"""Input reliance: how much a policy's denoising loss depends on each of its inputs, measured offline.

A policy can fit its demonstrations through proprioception alone, continuing the motion it is in,
and still fail in closed loop, where nothing but the images says where the object is (the "copycat
problem" of behaviour cloning with history). A low validation loss does not show it; swapping inputs
does. The epsilon loss on held-out windows is measured with every input intact, then with one input
(all cameras' images, one camera's images, the depth, the proprioception) taken from a window of
another episode, under the same noise and diffusion steps. A loss ratio near 1 means the policy does
not use that input.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import torch
from lightning.fabric.utilities.apply_func import apply_to_collection, move_data_to_device

from cage import constants as K
from cage.data.datamodule import DemoDataModule
from cage.policies.base import DiffusionPolicy
from cage.utils import refuse_to_replace, write_atomic


def policy_reliance(
    policy_folder: str | Path,
    shards: str,
    split: Literal["val", "train"] = "val",
    windows: int = 256,
    val_episodes: float | int = 0.1,
    split_seed: int = 42,
    batch_size: int = 32,
    seed: int = 0,
    out: str | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Input reliance of an exported policy on windows of a shard set.

    Args:
        policy_folder: the exported policy folder.
        shards: the shard set (a folder with manifest.json, a glob or a brace pattern of its tars).
        split: "val": the held-out episodes; "train": the others.
        windows: windows drawn at random from the split's episodes.
        val_episodes: held-out episodes, as in training (`DemoDataModule`'s default).
        split_seed: seed of the validation split, as in training (the data module's ``seed``).
        batch_size: windows per forward pass.
        seed: seed of the window subset, the noise, the diffusion steps and the swap partners.
        out: also write the result to this JSON file.
        overwrite: replace the file ``out`` if it exists.

    Returns:
        `input_reliance`'s result, plus ``policy``, ``shards`` and ``split``.
    """
    if out is not None:
        refuse_to_replace(Path(out), overwrite, "an input-reliance result")
        Path(out).parent.mkdir(parents=True, exist_ok=True)  # now: the result comes after minutes of work
    policy = DiffusionPolicy.from_pretrained(policy_folder)
    bounds = policy.action_codec.bounds()  # the policy's normalization, whatever these shards span
    data = DemoDataModule(
        shards,
        batch_size=batch_size,
        num_workers=0,
        val_episodes=val_episodes,
        color_jitter=False,  # with no geometric augmentation either: the centre crop, as validation
        workspace_low=bounds["workspace_low"],
        workspace_high=bounds["workspace_high"],
        width_max=bounds["width_max"],
        reach=bounds["reach"],
        seed=split_seed,
        spec=policy.data_spec,
    )
    data.setup("validate")
    stream = data.val_set if split == "val" else data.train_set
    if stream is None:
        raise ValueError(f"{shards}: no held-out episodes with {val_episodes=}; use split='train'")
    windows_batch = gather_windows(iter(stream), windows, stream.num_windows, seed)
    result = input_reliance(policy, windows_batch, batch_size=batch_size, seed=seed)
    result = {"policy": str(policy_folder), "shards": str(shards), "split": split, **result}
    if out is not None:
        write_atomic(Path(out), json.dumps(result, indent=2).encode())
    return result


def gather_windows(batches: Iterable[dict[str, Any]], num_windows: int, total: int, seed: int = 0) -> dict:
    """A seeded random subset of ``num_windows`` of the ``total`` windows a loader yields, as one batch.

    Only the chosen windows are kept while the loader streams, so memory is bounded by the subset.
    """
    if num_windows < 1:
        raise ValueError(f"num_windows must be >= 1, got {num_windows}")
    generator = torch.Generator().manual_seed(seed)
    chosen = torch.randperm(total, generator=generator)[: min(num_windows, total)].sort().values
    parts, offset = [], 0
    for batch in batches:
        size = len(batch[K.ACTION])
        rows = chosen[(chosen >= offset) & (chosen < offset + size)] - offset
        if len(rows):
            parts.append(_index(batch, rows))
        offset += size
    if not parts:
        raise ValueError("the loader yielded no windows")
    return _concat(parts)


def input_reliance(
    policy: DiffusionPolicy, windows: dict[str, Any], batch_size: int = 32, seed: int = 0
) -> dict[str, Any]:
    """Denoising loss with each input intact and swapped with another episode's window.

    Args:
        policy: the policy, in eval mode.
        windows: one batch of held-out windows (``gather_windows``), from at least two episodes.
        batch_size: windows per forward pass.
        seed: seed of the noise, the diffusion steps and the swap partners.

    Returns:
        ``windows``, ``episodes`` and ``loss``: input -> mean epsilon MSE, first ``"intact"``, then
        ``"images"``, ``"images/<camera>"`` (with several cameras), ``"depth"`` and ``"proprio"`` (for
        the inputs the policy reads).
    """
    episodes = windows[K.EPISODE_INDEX]
    if len(episodes.unique()) < 2:
        raise ValueError("input_reliance needs windows of at least two episodes to swap inputs between")
    generator = torch.Generator().manual_seed(seed)
    partner = _partners(episodes, generator)
    actions = windows[K.ACTION]
    noise = torch.randn(actions.shape, generator=generator)
    steps = policy.noise_scheduler.config.num_train_timesteps
    timesteps = torch.randint(0, steps, (len(actions),), generator=generator)

    swaps: dict[str, tuple[str, str | None] | None] = {"intact": None, "images": (K.IMAGES, None)}
    cameras = list(windows[K.IMAGES])
    if len(cameras) > 1:
        swaps.update({f"images/{c}": (K.IMAGES, c) for c in cameras})
    if policy.data_spec.depth_cameras:
        swaps["depth"] = (K.DEPTH, None)
    if policy.data_spec.proprio:
        swaps["proprio"] = (K.PROPRIO, None)

    loss = {}
    for name, swap in swaps.items():
        total = 0.0
        for start in range(0, len(actions), batch_size):
            rows = torch.arange(start, min(start + batch_size, len(actions)))
            batch = _index(windows, rows)
            if swap is not None:
                key, camera = swap
                other = _index(windows[key], partner[rows])
                batch[key] = other if camera is None else {**batch[key], camera: other[camera]}
            batch, batch_noise, batch_timesteps = move_data_to_device(
                (batch, noise[rows], timesteps[rows]), policy.device
            )
            with torch.no_grad():
                value = policy.compute_loss(batch, batch_noise, batch_timesteps)
            total += float(value) * len(rows)
        loss[name] = total / len(actions)
    return {"windows": len(actions), "episodes": len(episodes.unique()), "loss": loss}


def format_reliance(result: dict[str, Any]) -> str:
    """The loss per swapped input and its ratio to the intact loss, as a text table."""
    intact = result["loss"]["intact"]
    split = f" ({result['split']} split)" if "split" in result else ""
    lines = [
        f"denoising loss on {result['windows']} windows of {result['episodes']} episodes{split}, "
        "each input swapped with another episode's (ratio ~1: the input is not used)",
        f"{'input':<20}{'loss':>10}{'x intact':>10}",
    ]
    for name, value in result["loss"].items():
        ratio = value / intact if intact > 0 else math.nan
        lines.append(f"{name:<20}{value:>10.4f}{ratio:>10.2f}")
    return "\n".join(lines)


def _partners(episodes: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """For each window, a random window of another episode."""
    partner = torch.empty_like(episodes)
    for i, episode in enumerate(episodes.tolist()):
        others = (episodes != episode).nonzero().flatten()
        partner[i] = others[torch.randint(len(others), (1,), generator=generator)]
    return partner


def _index(batch: Any, rows: torch.Tensor) -> Any:
    return apply_to_collection(batch, torch.Tensor, lambda tensor: tensor[rows])


def _concat(parts: list[Any]) -> Any:
    if isinstance(parts[0], dict):
        return {k: _concat([p[k] for p in parts]) for k in parts[0]}
    return torch.cat(parts)
