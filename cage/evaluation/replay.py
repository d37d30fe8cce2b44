"""Open-loop replay: a policy's action chunks on recorded observations, against the demonstration.

``cage replay --policy FOLDER --shards DIR`` (`policy_replay`) writes, per episode, the error of the
sampled chunks and of a "stay where you are" chunk, a plot of the predicted chunks over the demonstrated
trajectory, and a blindness check: the same frames, poses and noise with another episode's images must
change the chunks (a policy that predicts about the same chunk whatever it sees has learned an average
motion, not the task).

Every frame t of a recorded episode becomes the observation a robot would have sent at t: the raw frames
t-T_o+1..t (the first frame repeated before the start, as the deployment's history), the measured TCP
poses, and depth and calibration for the policies that read them. The chunk the policy samples for it
(`predict_action`, robot frame) is compared with the actions demonstrated at t..t+T_a-1 (the last one
repeated past the end) and with a chunk that stays where the gripper is.

The frames and chunks are cut here from the recorded episode directly, not through the data module's
windowing: replay checks training's windows, normalization and frames against the recording.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cage import constants as K
from cage.data.episode import Episode
from cage.data.spec import DataSpec
from cage.utils import refuse_to_replace, write_atomic

# Below this share of the hold error, chunks that another episode's images leave unchanged are flagged.
BLIND_RATIO = 0.05


@dataclass(frozen=True)
class EpisodeReplay:
    """A policy's chunks on every frame of one episode.

    Attributes:
        predicted: (T, T_a, 10) sampled chunks, robot frame.
        demonstrated: (T, T_a, 10) the recorded actions t..t+T_a-1.
        current: (T, 10) the measured pose at each frame (the "stay where you are" chunk repeats it).
    """

    predicted: np.ndarray
    demonstrated: np.ndarray
    current: np.ndarray

    @property
    def xyz_error(self) -> float:
        """Mean distance (m) of the predicted chunk positions from the demonstrated ones."""
        return float(np.linalg.norm(self.predicted[..., :3] - self.demonstrated[..., :3], axis=-1).mean())

    @property
    def hold_error(self) -> float:
        """The same for a chunk that holds the current position."""
        return float(np.linalg.norm(self.current[:, None, :3] - self.demonstrated[..., :3], axis=-1).mean())


def recorded_observations(
    episode: Episode, spec: DataSpec, depth_scale: float = 1000.0
) -> tuple[dict[str, Any], np.ndarray]:
    """The observation a robot would have sent at every frame of ``episode``, and the chunks demonstrated.

    Args:
        episode: a recorded episode.
        spec: what the policy reads (cameras, T_o, T_a, depth cameras, proprioception).
        depth_scale: depth units per metre in the recording (the manifest's ``depth_scale``).

    Returns:
        ``predict_action``'s observation batch over the T frames (``IMAGES`` camera -> uint8
        (T, T_o, H, W, 3); ``PROPRIO`` (T, T_o, 10); ``DEPTH``, ``INTRINSICS`` and ``EXTRINSICS`` for the
        depth cameras), and the demonstrated chunks (T, T_a, 10).
    """
    num_frames = len(episode.proprio)
    frames = np.arange(num_frames)
    history = np.clip(frames[:, None] + np.arange(1 - spec.obs_horizon, 1), 0, None)  # (T, T_o)
    chunks = np.minimum(frames[:, None] + np.arange(spec.action_horizon), num_frames - 1)  # (T, T_a)
    missing = sorted(set(spec.cameras) - set(episode.frames))
    if missing:
        raise KeyError(f"the episode has no frames of cameras {missing}; it has {sorted(episode.frames)}")
    obs: dict[str, Any] = {
        K.IMAGES: {c: torch.from_numpy(episode.frames[c][history]) for c in spec.cameras},
        K.PROPRIO: torch.from_numpy(episode.proprio[history]),
    }
    if spec.depth_cameras:
        obs[K.DEPTH] = {
            c: torch.from_numpy(episode.depth[c][history].astype(np.float32) / depth_scale)
            for c in spec.depth_cameras
        }
        for key, values in ((K.INTRINSICS, episode.intrinsics), (K.EXTRINSICS, episode.extrinsics)):
            obs[key] = {
                c: torch.as_tensor(values[c], dtype=torch.float32).expand(num_frames, *values[c].shape)
                for c in spec.depth_cameras
            }
    return obs, episode.action[chunks]


def replay_episode(
    policy: Any,
    episode: Episode,
    depth_scale: float = 1000.0,
    batch_size: int = 64,
    seed: int = 0,
    images_from: Episode | None = None,
) -> EpisodeReplay:
    """Sample the policy's chunk at every frame of a recorded episode.

    Args:
        policy: a `DiffusionPolicy` (or anything with its ``data_spec`` and ``predict_action``), in eval mode.
        episode: the recorded episode.
        depth_scale: depth units per metre in the recording.
        batch_size: frames per ``predict_action`` call.
        seed: seed of the sampling noise (the same seed, the same noise per frame).
        images_from: another episode whose images (frame by frame, its last one repeated) replace this
            one's, for the blindness check; poses and depth stay this episode's.
    """
    obs, demonstrated = recorded_observations(episode, policy.data_spec, depth_scale)
    if images_from is not None:
        other, _ = recorded_observations(images_from, policy.data_spec, depth_scale)
        rows = np.minimum(np.arange(len(demonstrated)), len(images_from.proprio) - 1)
        obs[K.IMAGES] = {camera: frames[rows] for camera, frames in other[K.IMAGES].items()}
    generator = torch.Generator().manual_seed(seed)
    predicted = []
    num_frames = len(demonstrated)
    for start in range(0, num_frames, batch_size):
        rows = slice(start, min(start + batch_size, num_frames))
        part = _rows(obs, rows)
        noise = torch.randn(rows.stop - rows.start, policy.action_horizon, K.ACTION_DIM, generator=generator)
        with torch.no_grad():
            chunk = policy.predict_action(part, noise=noise.to(policy.device))
        predicted.append(torch.as_tensor(chunk).detach().cpu().numpy())
    return EpisodeReplay(np.concatenate(predicted), demonstrated, episode.proprio.copy())


def policy_replay(
    policy_folder: str | Path,
    shards: str,
    episodes: Sequence[int] | None = None,
    batch_size: int = 64,
    seed: int = 0,
    out: str | Path | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Replay an exported policy on recorded episodes (open loop) and check that it reads its images.

    Args:
        policy_folder: the exported policy folder.
        shards: the shard set (a folder with manifest.json, a glob or a brace pattern of its tars).
        episodes: episode indices to replay (default: the first four).
        batch_size: frames per ``predict_action`` call.
        seed: seed of the sampling noise.
        out: write ``replay.json`` and ``episode-<index>.png`` (predicted chunks over the demonstration)
            into this folder.
        overwrite: replace a replay already in ``out`` (its plots of other episodes go with it).

    Returns:
        ``policy``, ``shards``, ``episodes``: one entry per episode (``index``, ``frames``, ``xyz_error_m``,
        ``hold_error_m``, ``hold_ratio``: how many times closer than holding still, and
        ``image_sensitivity_m``: how far another episode's images move the chunks), and ``blind``:
        the check's verdict with the rule it applied.
    """
    from cage.data.shards import iter_episodes, resolve_shards
    from cage.policies import DiffusionPolicy

    if out is not None:
        refuse_to_replace(Path(out) / "replay.json", overwrite, "a replay")
    policy = DiffusionPolicy.from_pretrained(policy_folder)
    shard_set = resolve_shards(shards)
    known = [entry["index"] for entry in shard_set.episodes]
    chosen = list(known[:4] if episodes is None else episodes)
    unknown = sorted(set(chosen) - set(known))
    if unknown or not chosen:
        raise ValueError(
            f"{shards}: no episodes {unknown or chosen} (the set has {len(known)}, indexed from 0)"
        )
    keys = {entry["key"] for entry in shard_set.episodes if entry["index"] in chosen}
    recorded = {e["index"]: episode for e, episode in iter_episodes(shard_set, keys=keys)}
    rows, replays = replay_episodes(
        policy,
        [recorded[i] for i in chosen],
        chosen,
        float(shard_set.manifest["depth_scale"]),
        batch_size,
        seed,
    )
    document = {
        "policy": str(policy_folder),
        "shards": str(shards),
        "episodes": rows,
        "blind": blindness(rows),
    }
    if out is not None:
        from cage.evaluation.plots import plot_replay

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        plotted = {f"episode-{index}.png" for index in chosen}
        for stale in out.glob("episode-*.png"):  # a replaced replay's other episodes
            if stale.name not in plotted:
                stale.unlink()
        for index, replay in zip(chosen, replays, strict=True):
            write_atomic(
                out / f"episode-{index}.png",
                plot_replay(replay, f"{Path(policy_folder).name}, episode {index}"),
            )
        write_atomic(out / "replay.json", json.dumps(document, indent=2).encode())
    return document


def replay_episodes(
    policy: Any,
    episodes: Sequence[Episode],
    indices: Sequence[int],
    depth_scale: float = 1000.0,
    batch_size: int = 64,
    seed: int = 0,
) -> tuple[list[dict[str, Any]], list[EpisodeReplay]]:
    """`replay_episode` on each episode, and the blindness check: each episode once more with the images of
    the next one in the list (the last with the first's). Returns a summary row and the replay per episode."""
    rows, replays = [], []
    for position, (index, episode) in enumerate(zip(indices, episodes, strict=True)):
        replay = replay_episode(policy, episode, depth_scale, batch_size, seed)
        row = {
            "index": index,
            "frames": len(replay.current),
            "xyz_error_m": replay.xyz_error,
            "hold_error_m": replay.hold_error,
            "hold_ratio": replay.hold_error / max(replay.xyz_error, 1e-12),
        }
        if len(episodes) > 1:
            other = (position + 1) % len(episodes)
            swapped = replay_episode(
                policy, episode, depth_scale, batch_size, seed, images_from=episodes[other]
            )
            moved = np.linalg.norm(swapped.predicted[..., :3] - replay.predicted[..., :3], axis=-1).mean()
            row.update(images_from=indices[other], image_sensitivity_m=float(moved))
        rows.append(row)
        replays.append(replay)
    return rows, replays


def blindness(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The verdict of the blindness check over `replay_episodes`' rows, with the rule it applies."""
    rule = (
        "the same poses and noise with another episode's images move the chunks by less than "
        f"{BLIND_RATIO:.0%} of the hold error"
    )
    if not all("image_sensitivity_m" in row for row in rows):
        return {"rule": rule, "blind": None, "note": "needs at least two episodes"}
    ratios = [row["image_sensitivity_m"] / max(row["hold_error_m"], 1e-12) for row in rows]
    return {
        "rule": rule,
        "blind": bool(np.mean(ratios) < BLIND_RATIO),
        "sensitivity_over_hold": float(np.mean(ratios)),
    }


def format_replay(document: dict[str, Any]) -> str:
    """The per-episode errors and the blindness verdict, as a text table."""
    lines = [
        "open-loop replay: mean xyz distance of the sampled chunks from the demonstrated ones, and of a "
        "chunk that holds the current position",
        f"{'episode':>8}{'frames':>8}{'policy m':>10}{'hold m':>10}{'x closer':>10}{'images move m':>15}",
    ]
    for row in document["episodes"]:
        moved = f"{row['image_sensitivity_m']:>15.4f}" if "image_sensitivity_m" in row else f"{'-':>15}"
        lines.append(
            f"{row['index']:>8}{row['frames']:>8}{row['xyz_error_m']:>10.4f}{row['hold_error_m']:>10.4f}"
            f"{row['hold_ratio']:>10.2f}{moved}"
        )
    blind = document["blind"]
    if blind["blind"] is None:
        lines.append(f"blindness check skipped: {blind['note']}")
    else:
        verdict = (
            "BLIND: it predicts about the same chunks whatever it sees"
            if blind["blind"]
            else "reads its images"
        )
        lines.append(
            f"blindness check ({blind['rule']}): {blind['sensitivity_over_hold']:.2f} x hold -> {verdict}"
        )
    return "\n".join(lines)


def _rows(obs: Any, rows: slice) -> Any:
    if isinstance(obs, dict):
        return {key: _rows(value, rows) for key, value in obs.items()}
    return obs[rows]
