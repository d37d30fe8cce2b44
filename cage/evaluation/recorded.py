"""Observations in the simulator as the training data recorded them.

Training frames were rendered at the shard set's image size, JPEG-encoded into the shards and decoded
again before the policy's resize and crop. `evaluate` renders at that size and passes every RGB frame
through the same codec, so a policy meets the same pixels in closed loop as in training (a block a few
pixels wide looks different rendered natively at the crop's scale, or without compression).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from cage.constants import IMAGES
from cage.data.frame_codec import jpeg_round_trip


def recorded_image_size(manifest: Mapping[str, Any] | None, cameras: Sequence[str]) -> int | None:
    """The side of the square frames that ``manifest`` records for all of ``cameras``; None if unknown.

    None when the manifest is missing, lacks a camera, or its frames are not squares of one size (the
    simulator renders every camera square, at one size).
    """
    layout = (manifest or {}).get("cameras", {})
    sides = {(layout[c].get("height"), layout[c].get("width")) for c in cameras if c in layout}
    if len(sides) != 1 or any(c not in layout for c in cameras):
        return None
    height, width = sides.pop()
    return int(height) if height == width and height else None


class RecordedFrames:
    """An environment whose observations' RGB frames pass through the training data's JPEG codec.

    Args:
        env: the environment (``reset`` and ``step`` return observations with ``IMAGES``).
        quality: JPEG quality of the shards (``manifest.json: jpeg_quality``).
    """

    def __init__(self, env: Any, quality: int) -> None:
        if not 1 <= int(quality) <= 100:
            raise ValueError(f"JPEG quality must be in [1, 100], got {quality=}")
        self.env, self.quality = env, int(quality)

    def reset(self, init: dict[str, Any] | None = None) -> dict[str, Any]:
        return self._as_recorded(self.env.reset(init))

    def step(self, action: Any) -> dict[str, Any]:
        return self._as_recorded(self.env.step(action))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)  # success, stages, task_info, camera_params, close, ...

    def _as_recorded(self, obs: dict[str, Any]) -> dict[str, Any]:
        images = {camera: jpeg_round_trip(frame, self.quality) for camera, frame in obs[IMAGES].items()}
        return {**obs, IMAGES: images}
