"""Frames of a video file at given times, the nearest frame to each (PyAV)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

_SLACK = 1e-6  # seconds: float32 timestamps and rational pts times round differently


class VideoFrameError(ValueError):
    """A video that lacks the frames asked for; the message names the file."""


def decode_frames(path: Path, times: np.ndarray, fps: float, where: str) -> np.ndarray:
    """uint8 (T, H, W, 3): for each time (s), the frame of ``path`` whose pts time is nearest it.

    Seeks to the keyframe before the first time and stops after the last, so an episode in the middle
    of a v3.0 file costs its own frames (and one GOP), not the whole file.
    """
    av = require_av()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such video ({where})")
    times = np.asarray(times, dtype=np.float64)
    tolerance = 0.5 / fps + _SLACK
    low, high = times.min() - tolerance, times.max() + tolerance
    stamps, images = [], []
    with av.open(str(path)) as container:
        if not container.streams.video:
            raise VideoFrameError(f"{path}: no video stream ({where})")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        if low > 0:
            container.seek(int(low / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in container.decode(stream):
            if frame.time is not None and frame.time > high:
                break
            if frame.time is not None and frame.time >= low:
                stamps.append(frame.time)
                images.append(frame.to_ndarray(format="rgb24"))
    if not images:
        raise VideoFrameError(f"{path}: no frame between {low:.3f} s and {high:.3f} s ({where})")
    order = np.argsort(stamps, kind="stable")
    sorted_stamps = np.asarray(stamps)[order]
    right = np.clip(np.searchsorted(sorted_stamps, times), 0, len(order) - 1)
    left = np.clip(right - 1, 0, len(order) - 1)
    nearest = np.where(
        np.abs(sorted_stamps[left] - times) <= np.abs(sorted_stamps[right] - times), left, right
    )
    bad = np.abs(sorted_stamps[nearest] - times) > tolerance
    if bad.any():
        i = int(np.argmax(bad))
        raise VideoFrameError(
            f"{path}: frame {i} ({where}) is at {times[i]:.4f} s of the video, the nearest video frame at "
            f"{sorted_stamps[nearest[i]]:.4f} s, more than half a frame period (1/{fps:g} s) away"
        )
    return np.stack([images[order[k]] for k in nearest])


def require_av() -> Any:
    """The ``av`` module (PyAV), or an ImportError that says how to install it."""
    try:
        import av
    except ImportError as exc:
        raise ImportError("decoding videos needs PyAV: pip install 'cage[lerobot]' (or av)") from exc
    return av
