"""Rollout videos: every camera side by side, a caption bar, encoded as mp4 (imageio) or GIF (Pillow)."""

from __future__ import annotations

import importlib.util
import io
from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

CAPTION_HEIGHT = 14
MACRO_BLOCK = 16


def compose(images: dict[str, np.ndarray], caption: str = "") -> np.ndarray:
    """Cameras side by side (in dict order) under a one-line caption.

    Args:
        images: camera -> uint8 (H_c, W_c, 3); shorter images are padded at the bottom with black.
        caption: text of the caption bar.

    Returns:
        uint8 (CAPTION_HEIGHT + max H_c, sum W_c, 3).
    """
    height = max(image.shape[0] for image in images.values())
    tiles = [np.pad(image, ((0, height - image.shape[0]), (0, 0), (0, 0))) for image in images.values()]
    strip = np.concatenate(tiles, axis=1)  # (H, sum W, 3)
    canvas = Image.new("RGB", (strip.shape[1], CAPTION_HEIGHT + height))
    canvas.paste(Image.fromarray(strip), (0, CAPTION_HEIGHT))
    ImageDraw.Draw(canvas).text((2, 1), caption, fill=(255, 255, 255))
    return np.asarray(canvas)


def mp4_available() -> bool:
    """Whether imageio can write mp4 here (through its ffmpeg plugin, package imageio-ffmpeg)."""
    has = importlib.util.find_spec
    return has("imageio") is not None and has("imageio_ffmpeg") is not None


def encode_video(frames: Sequence[np.ndarray], fps: float) -> tuple[bytes, str]:
    """Encode frames as mp4 when imageio can, else as a looping GIF.

    Args:
        frames: uint8 (H, W, 3) images of equal size.
        fps: playback frames per second.

    Returns:
        The file's bytes and its suffix (".mp4" or ".gif").
    """
    if not frames:
        raise ValueError("a video needs at least one frame")
    if mp4_available():
        import imageio.v3 as iio

        # H.264 works on 16 x 16 macro blocks: pad with black rather than let ffmpeg resize.
        height, width = frames[0].shape[:2]
        pad = ((0, 0), (0, -height % MACRO_BLOCK), (0, -width % MACRO_BLOCK), (0, 0))
        return iio.imwrite("<bytes>", np.pad(np.stack(frames), pad), extension=".mp4", fps=fps), ".mp4"
    images = [Image.fromarray(frame) for frame in frames]
    buffer = io.BytesIO()
    images[0].save(
        buffer,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(1000 / fps),
        loop=0,
    )
    return buffer.getvalue(), ".gif"
