"""Encoder tokens of recent frames, so that a prediction encodes only the frames new since the last one.

A policy predicting every N control steps from T_o frames per camera sees min(N, T_o) new frames per
camera and call; the rest were encoded by an earlier call. Each frame is encoded on its own (no encoder
mixes frames), so its tokens can be kept. Entries are addressed by the frame's content (its cropped
uint8 pixels, camera, device and precision): a hit is a frame with the same bytes, whose tokens are the
same, so a reset or refilled history cannot reach stale tokens, nor a moved policy another device's. The
encoder's weights are not in the address: after they change the cache must be cleared (`DiffusionPolicy`
does on its `load_state_dict` and `train()`). Each call keeps only the entries it used: the cache holds
one window of frames per episode of the batch.
"""

from __future__ import annotations

import hashlib
from typing import Protocol

import torch
from einops import rearrange


class FrameEncoder(Protocol):
    """An encoder whose tokens of a frame depend on that frame alone (`DINOv2Encoder`, `KeypointEncoder`)."""

    cameras: tuple[str, ...]

    def encode_frames(self, frames: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]: ...


def _precision(device: torch.device) -> torch.dtype | None:
    return torch.get_autocast_dtype(device.type) if torch.is_autocast_enabled(device.type) else None


class FrameTokenCache:
    """Tokens (L, D) per frame, by content; `tokens` encodes the frames it does not hold in one
    ``encode_frames`` call (one backbone call per camera, or one for all on a shared DINOv2 base)."""

    def __init__(self) -> None:
        self._tokens: dict[tuple, torch.Tensor] = {}
        self.hits = 0  # frames served from the cache, over the cache's life
        self.misses = 0  # frames encoded

    def clear(self) -> None:
        """Forget every frame (a new episode, or new encoder weights)."""
        self._tokens.clear()

    def tokens(self, encoder: FrameEncoder, images: dict[str, torch.Tensor]) -> torch.Tensor:
        """camera -> uint8 (B, T, 3, S, S) frames -> (B, N_cam, T, L, D) tokens, as ``encoder(images)``."""
        first = images[encoder.cameras[0]]
        batch, steps = first.shape[:2]
        precision = _precision(first.device)
        keys: dict[str, list[tuple]] = {}
        new: dict[str, dict[tuple, torch.Tensor]] = {}
        for camera in encoder.cameras:
            frames = rearrange(images[camera], "b t c h w -> (b t) c h w")
            pixels = frames.contiguous().cpu().numpy()
            keys[camera] = [
                (
                    camera,
                    first.device,
                    precision,
                    frame.shape,
                    hashlib.blake2b(frame.data, digest_size=16).digest(),
                )
                for frame in pixels
            ]
            missing = {}
            for key, frame in zip(keys[camera], frames, strict=True):
                if key not in self._tokens and key not in missing:  # repeated frames are encoded once
                    missing[key] = frame
            if missing:
                new[camera] = missing
        if new:
            encoded = encoder.encode_frames({c: torch.stack(list(f.values())) for c, f in new.items()})
            for camera, missing in new.items():
                self._tokens.update(zip(missing, encoded[camera], strict=True))
        used = [key for camera in encoder.cameras for key in keys[camera]]
        self.misses += sum(len(f) for f in new.values())
        self.hits += len(used) - sum(len(f) for f in new.values())
        self._tokens = {key: self._tokens[key] for key in used}
        stacked = torch.stack([self._tokens[key] for key in used])  # ((n b t), l, d)
        return rearrange(stacked, "(n b t) l d -> b n t l d", b=batch, t=steps)
