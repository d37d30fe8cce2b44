"""`cage data inspect`: a shard set as the network receives it, and what in it looks wrong.

- The summary: episodes, frames per camera, fps, the poses' ranges in metres and degrees and after the
  normalization a policy trains with (the data's own, or a policy's), with the share of normalized values
  that DDIM's ``clip_sample`` cuts (outside [-1, 1]).
- Problems, each naming the episode and the frame (`find_problems`): a camera whose frames never change,
  repeated timestamps or gaps, commanded positions outside the workspace box, a gripper width that never
  changes, an object whose recorded position projects outside a fixed camera's crop.
- Pictures of chosen episodes (`cage.data.figures`): a training window's inputs after resize, crop and
  augmentation, several draws side by side, and the action trajectory with its T_a windows.

Everything goes through the data module the policy trains on (`DemoDataModule`, its spec, codec and
augmenter), so what is drawn is what training serves.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping, Sequence
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from cage.constants import CONFIG_FILENAME, IMAGES
from cage.data.actions import ActionCodec, pose10_to_matrix, rotation_angle
from cage.data.augment import center_crop, sample_seed
from cage.data.checks import Problem, find_problems
from cage.data.datamodule import DemoDataModule
from cage.data.figures import DIMENSION_NAMES, plot_action_windows, plot_window_inputs
from cage.data.manifest import WORKSPACE_MARGIN, resolve_shards
from cage.data.shards import iter_episodes
from cage.data.spec import DataSpec
from cage.data.windows import DecodedEpisode
from cage.utils import progress_bar, write_atomic

# The data module's options that shape what a window looks like (the rest is batching and loading).
WINDOW_OPTIONS = (
    "filter_frames", "frame_filter_thresholds", "color_jitter", "hue_jitter", "geometric_augmentation",
    "geometric_cameras", "seed",
)  # fmt: skip


def inspect_shards(
    shards: str,
    episodes: list[int] | None = None,
    policy: str | None = None,
    out: str | None = None,
    obs_horizon: int = 2,
    action_horizon: int = 20,
    image_size: int | None = None,
    resize_size: int | None = None,
    frame: int | None = None,
    draws: int = 4,
    workspace_low: list[float] | None = None,
    workspace_high: list[float] | None = None,
    tracking_uri: str | None = None,
) -> dict[str, Any]:
    """Summarize a shard set, list its problems and draw what the network receives from it.

    Args:
        shards: the shard set (a folder with manifest.json, a glob or a brace pattern).
        episodes: episodes to draw (default: the first two).
        policy: a policy folder (or ``runs:/`` / ``models:/``): its data spec, normalization and training
            augmentation are used, and the pictures and report are logged on its MLflow run when it has one.
        out: output folder (default: ``outputs/inspect/<shard folder name>``).
        obs_horizon: T_o without ``policy``.
        action_horizon: T_a without ``policy``.
        image_size: the crop side without ``policy`` (default: 0.875 of ``resize_size``, as 224 of 256).
        resize_size: the resize side without ``policy`` (default: the frames' shorter side, at most 256).
        frame: the frame each drawn window is anchored at (default: each episode's middle frame).
        draws: augmentation draws drawn beside the un-augmented crop.
        workspace_low: (x, y, z) lower corner of the workspace box that commanded positions must stay in
            (default: the policy's normalization box, else the measured TCP positions widened by 5 cm).
        workspace_high: its upper corner.
        tracking_uri: MLflow store of ``runs:/`` and ``models:/`` policies.

    Returns:
        The ``inspect.json`` document: ``summary``, ``problems`` and ``settings``.
    """
    from cage import tracking

    if draws < 0:
        raise ValueError(f"need draws >= 0, got {draws=}")
    if (workspace_low is None) != (workspace_high is None):
        raise ValueError(
            f"give both workspace_low and workspace_high or neither: {workspace_low=} {workspace_high=}"
        )
    shard_set = resolve_shards(shards)
    out = Path(out) if out is not None else Path("outputs") / "inspect" / shard_set.manifest_path.parent.name
    resolving = (
        tracking.resolve_policy(policy, tracking_uri) if policy is not None else nullcontext((None, None))
    )
    with resolving as (folder, reference):
        spec, codec, options = _policy_view(folder) if folder is not None else (None, None, {})
        if spec is None:
            spec = default_spec(shard_set.manifest, obs_horizon, action_horizon, image_size, resize_size)
        data = DemoDataModule(
            shards, spec=spec, val_episodes=0, num_workers=0, workspace_low=workspace_low,
            workspace_high=workspace_high, **options,
        )  # fmt: skip
        data.setup("fit")
        codec = codec or data.action_codec
        box = _workspace_box(shard_set.manifest, workspace_low, workspace_high, codec if folder else None)
        if spec.action_frame is not None:  # the policy's box and a given one are in the frame it is served
            box = (*box[:2], f"{box[2]}, in the {spec.action_frame} camera's frame")
        document, pictures = _inspect(data, spec, codec, box, episodes, frame, draws)
        document["settings"] = {
            "shards": str(shards), "policy": policy, "spec": asdict(spec), "data_options": options,
            "normalization": codec.bounds(), "normalization_from": "policy" if folder else "data",
            "workspace_box": {"low": box[0].tolist(), "high": box[1].tolist(), "from": box[2]},
            "draws": draws, "out": str(out),
        }  # fmt: skip
        out.mkdir(parents=True, exist_ok=True)
        for name, png in pictures.items():
            write_atomic(out / name, png)
        write_atomic(out / "inspect.json", json.dumps(document, indent=2).encode())
        if reference is not None:
            reference.client().log_artifacts(reference.run_id, str(out), artifact_path="inspect")
    return document


def default_spec(
    manifest: Mapping[str, Any],
    obs_horizon: int,
    action_horizon: int,
    image_size: int | None,
    resize_size: int | None,
) -> DataSpec:
    """A spec over every camera of the data, sized from its frames when no policy gives one."""
    cameras = manifest["cameras"]
    shorter = min(min(c["height"], c["width"]) for c in cameras.values())
    resize_size = resize_size or min(shorter, 256)
    image_size = image_size or round(resize_size * 0.875)
    return DataSpec(
        tuple(cameras), obs_horizon, action_horizon, image_size=image_size, resize_size=resize_size
    )


def format_inspection(document: Mapping[str, Any]) -> str:
    """The summary and the problems as plain text."""
    summary = document["summary"]
    lines = [
        f"{summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']:g} fps "
        f"({summary['frames_per_episode']['min']}-{summary['frames_per_episode']['max']} per episode)",
        "cameras: " + ", ".join(
            f"{name} {c['height']}x{c['width']}" + (" + depth" if c["depth"] else "")
            for name, c in summary["cameras"].items()
        ),
        f"normalization: {document['settings']['normalization_from']}'s, "
        f"{document['settings']['normalization']['representation']}",
        f"{'':<9}{'physical min':>14}{'max':>10}{'normalized min':>16}{'max':>8}{'clipped':>9}",
    ]  # fmt: skip
    for stream in ("action", "proprio"):
        physical, normalized = summary["physical"][stream], summary["normalized"][stream]
        for dim in ("x", "y", "z", "width"):
            p, n = physical[dim], normalized[dim]
            lines.append(
                f"{stream[:6]} {dim:<2}{p['min']:>14.4f}{p['max']:>10.4f}{n['min']:>16.3f}{n['max']:>8.3f}"
                f"{n['clipped']:>9.2%}"
            )
        clipped = max(normalized[d]["clipped"] for d in DIMENSION_NAMES[3:9])
        lines.append(
            f"{stream[:6]} rotation: up to {physical['rotation_deg']:.1f} deg from its reference, "
            f"rot6d clipped {clipped:.2%}"
        )
    problems = document["problems"]
    lines.append(f"problems: {len(problems) or 'none found'}")
    lines += [f"- [{p['kind']}] {p['message']}" for p in problems]
    lines.append(f"pictures and inspect.json in {document['settings']['out']}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- internals


def _policy_view(folder: Path) -> tuple[DataSpec, ActionCodec, dict[str, Any]]:
    """A policy folder's spec, normalization and the window options of the run that trained it."""
    from cage.policies import DiffusionPolicy

    policy = DiffusionPolicy.from_pretrained(folder)
    options: dict[str, Any] = {}
    config = Path(folder) / CONFIG_FILENAME
    if config.is_file():
        data = (yaml.safe_load(config.read_text()) or {}).get("data") or {}
        options = {k: data[k] for k in WINDOW_OPTIONS if data.get(k) is not None}
    return policy.data_spec, policy.action_codec, options


def _workspace_box(
    manifest: Mapping[str, Any],
    low: Sequence[float] | None,
    high: Sequence[float] | None,
    codec: ActionCodec | None,
) -> tuple[np.ndarray, np.ndarray, str]:
    if low is not None:
        return np.asarray(low, float), np.asarray(high, float), "given"
    if codec is not None:
        return codec.workspace_low.double().numpy(), codec.workspace_high.double().numpy(), "the policy's"
    stats = manifest["stats"]["proprio"]
    low = np.asarray(stats["min"][:3], float) - WORKSPACE_MARGIN
    high = np.asarray(stats["max"][:3], float) + WORKSPACE_MARGIN
    return low, high, f"the measured TCP positions +- {WORKSPACE_MARGIN * 100:g} cm"


def _inspect(
    data: DemoDataModule,
    spec: DataSpec,
    codec: ActionCodec,
    box: tuple[np.ndarray, np.ndarray, str],
    chosen: list[int] | None,
    frame: int | None,
    draws: int,
) -> tuple[dict[str, Any], dict[str, bytes]]:
    stream = data.train_set
    shard_set, manifest = stream.shard_set, stream.shard_set.manifest
    indices = [e["index"] for e in shard_set.episodes]
    chosen = indices[:2] if chosen is None else list(chosen)
    if unknown := sorted(set(chosen) - set(indices)):
        raise ValueError(
            f"episodes {unknown} are not in {shard_set.manifest_path} (it has {indices[0]}..{indices[-1]})"
        )
    layout = manifest["cameras"]
    # The fixed cameras the policy reads (calibrated: objects project into them).
    crops = {c: spec.image_size for c in spec.cameras if layout[c]["extrinsics"] and layout[c]["intrinsics"]}
    problems: list[Problem] = []
    ranges = _Ranges(codec)
    pictures: dict[str, bytes] = {}
    depth_scale = float(manifest["depth_scale"])
    for entry, episode in progress_bar(
        iter_episodes(shard_set, depth_cameras=spec.depth_cameras),
        total=len(indices),
        desc="inspect",
        unit="episode",
    ):
        index = entry["index"]
        decoded = DecodedEpisode.from_episode(index, episode, spec, depth_scale)  # poses in the served frame
        problems += find_problems(
            index, episode, float(manifest["fps"]), box, crops, spec.resize_size, decoded.action.numpy()
        )
        if stream.frames is not None:
            decoded = decoded.select(stream.frames[index])
        chunks = ranges.add(decoded.proprio, decoded.action, spec)
        if index in chosen:
            t = decoded.num_frames // 2 if frame is None else frame
            if not 0 <= t < decoded.num_frames:
                raise ValueError(f"--frame {t} is outside episode {index}'s {decoded.num_frames} frames")
            pictures[f"inputs-episode-{index}.png"] = plot_window_inputs(
                _window_views(stream, decoded, t, draws), spec, title=f"episode {index}, window at frame {t}"
            )
            pictures[f"actions-episode-{index}.png"] = plot_action_windows(
                decoded.proprio.numpy(), decoded.action.numpy(), chunks, spec.action_horizon,
                title=f"episode {index}: commanded actions and T_a = {spec.action_horizon} windows "
                f"({codec.representation}, normalized below)",
            )  # fmt: skip
    lengths = [e["num_frames"] for e in shard_set.episodes]
    summary = {
        "episodes": len(indices),
        "frames": int(sum(lengths)),
        "frames_per_episode": {
            "min": int(min(lengths)),
            "max": int(max(lengths)),
            "mean": float(np.mean(lengths)),
        },
        "fps": float(manifest["fps"]),
        "cameras": {
            name: {k: c[k] for k in ("height", "width", "depth")} | {"frames": int(sum(lengths))}
            for name, c in layout.items()
        },  # fmt: skip
        **ranges.summary(),
    }
    return {"summary": summary, "problems": [asdict(p) for p in problems]}, pictures


def _window_views(stream: Any, decoded: DecodedEpisode, t: int, draws: int) -> dict[str, list[torch.Tensor]]:
    """camera -> [the centre crop, then ``draws`` augmentations] of the window at ``t``, each uint8
    (T_o, 3, S, S)."""
    images = decoded.window(t, stream.spec)[IMAGES]
    views = {c: [center_crop(x, stream.spec.image_size)] for c, x in images.items()}
    for draw in range(draws):
        # The seeds training uses for this window in epochs 0, 1, ...: the draws it would get.
        augmented = stream.augmenter(images, sample_seed(stream.seed, draw, decoded.index, t))
        for camera, x in augmented.items():
            views[camera].append(x)
    return views


class _Ranges:
    """Physical and normalized ranges of the windows served, accumulated episode by episode."""

    def __init__(self, codec: ActionCodec) -> None:
        self.codec = copy.deepcopy(codec).double()  # float64 throughout: a share clipped is a count
        self.physical: dict[str, list[np.ndarray]] = {"action": [], "proprio": []}
        self.normalized: dict[str, list[np.ndarray]] = {"action": [], "proprio": []}
        self.rotation = {"action": 0.0, "proprio": 0.0}

    def add(self, proprio: torch.Tensor, action: torch.Tensor, spec: DataSpec) -> np.ndarray:
        """Add one episode's windows; returns their normalized action chunks, (T, T_a, 10)."""
        num_frames = len(proprio)
        steps = torch.arange(num_frames)[:, None]
        chunk_rows = (steps + torch.arange(spec.action_horizon)).clamp(max=num_frames - 1)
        obs_rows = (steps + torch.arange(-spec.obs_horizon + 1, 1)).clamp(min=0)
        reference, _ = pose10_to_matrix(proprio.double())  # (T, 4, 4): "now" of each window
        with torch.no_grad():
            codec = self.codec
            for name, poses, rows in (("action", action, chunk_rows), ("proprio", proprio, obs_rows)):
                window = poses.double()[rows]  # (T, T_x, 10)
                encoded = codec.encode(window, reference if codec.is_relative else None)
                self.normalized[name].append(encoded.reshape(-1, 10).numpy())
                self.physical[name].append(poses.double().numpy())
                pose, _ = pose10_to_matrix(window)
                angle = rotation_angle(reference[:, None, :3, :3], pose[..., :3, :3])  # (T, T_x) from "now"
                self.rotation[name] = max(self.rotation[name], math.degrees(float(angle.max())))
                if name == "action":
                    chunks = encoded.float().numpy()
        return chunks

    def summary(self) -> dict[str, Any]:
        physical, normalized = {}, {}
        for name in ("action", "proprio"):
            p = np.concatenate(self.physical[name])
            physical[name] = {d: {"min": float(p[:, i].min()), "max": float(p[:, i].max())}
                              for d, i in (("x", 0), ("y", 1), ("z", 2), ("width", 9))}  # fmt: skip
            physical[name]["rotation_deg"] = self.rotation[name]
            n = np.concatenate(self.normalized[name])
            normalized[name] = {
                d: {"min": float(n[:, i].min()), "max": float(n[:, i].max()),
                    "clipped": float((np.abs(n[:, i]) > 1.0 + 1e-6).mean())}
                for i, d in enumerate(DIMENSION_NAMES)
            }  # fmt: skip
        return {"physical": physical, "normalized": normalized}
