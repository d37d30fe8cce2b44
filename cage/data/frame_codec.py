"""How a shard stores frames: RGB as JPEG (PIL encodes, libjpeg-turbo decodes), depth as 16-bit PNG.

Torch-free: the processes that write shards import it.
"""

from __future__ import annotations

import io

import numpy as np
import simplejpeg
from PIL import Image


def encode_jpeg(frame: np.ndarray, quality: int) -> bytes:
    """uint8 (H, W, 3) RGB -> a JPEG file's bytes at ``quality`` (PIL's encoder, 4:2:0 chroma)."""
    return _save(Image.fromarray(frame), "JPEG", quality=quality)


def decode_jpeg(data: bytes, out: np.ndarray | None = None) -> np.ndarray:
    """A JPEG file's bytes -> uint8 (H, W, 3) RGB, decoded into ``out`` when it is given.

    libjpeg-turbo through simplejpeg, at its defaults (the integer IDCT, fancy upsampling): the pixels
    PIL's decoder gives (every frame of make demo's shards compared), without PIL's copy out of its image.

    Raises:
        ValueError: the data is not a whole JPEG, or ``out`` does not fit it.
    """
    return simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out)


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(height, width) of a JPEG file's image, from its header alone."""
    height, width, *_ = simplejpeg.decode_jpeg_header(data)
    return height, width


def jpeg_round_trip(frame: np.ndarray, quality: int) -> np.ndarray:
    """An RGB frame (H, W, 3) uint8 as a training sample holds it: JPEG-encoded at ``quality``, decoded."""
    return decode_jpeg(encode_jpeg(frame, quality))


def encode_png(frame: np.ndarray) -> bytes:
    """A uint16 (H, W) depth frame -> a lossless 16-bit PNG file's bytes."""
    return _save(Image.fromarray(frame), "PNG")


def decode_png(data: bytes) -> np.ndarray:
    """A PNG file's bytes -> its array ((H, W) uint16 for depth).

    Raises:
        OSError: the data is not a whole PNG.
    """
    return np.asarray(Image.open(io.BytesIO(data)))


def _save(image: Image.Image, fmt: str, **options: object) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, fmt, **options)
    return buffer.getvalue()
