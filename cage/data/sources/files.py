"""Reading a recording's files, each failure one error of the converter's type naming the file."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")  # in the order a frame stored twice is looked for


def read_rgb_frames(paths: Sequence[Path], error: type[Exception], resize: int | None = None) -> np.ndarray:
    """uint8 (T, H, W, 3) from image files of one size.

    Args:
        paths: the frames, in time order.
        error: the exception raised for a file that cannot be decoded or has another size.
        resize: the frames' shorter side after decoding (default: as recorded).
    """
    if not paths:
        raise error("no frames to read")
    frames: list[np.ndarray] = []
    for path in paths:
        try:
            with Image.open(path) as image:
                image = image.convert("RGB")
                if resize is not None and min(image.size) != resize:
                    scale = resize / min(image.size)
                    size = (round(image.width * scale), round(image.height * scale))
                    image = image.resize(size, Image.BILINEAR)
                frames.append(np.asarray(image))
        except OSError as exc:  # a missing file too
            raise error(f"{path}: cannot decode ({exc})") from exc
        if frames[-1].shape != frames[0].shape:
            raise error(f"{path}: {frames[-1].shape[:2]} pixels, the first frame has {frames[0].shape[:2]}")
    return np.stack(frames)
