"""Rollout videos: cameras side by side under a caption, GIF without ffmpeg, mp4 with it."""

from __future__ import annotations

import importlib.util
import io

import numpy as np
import pytest
from PIL import Image

from cage.evaluation import media


def frames(n: int = 4) -> list[np.ndarray]:
    fixed = np.zeros((20, 30, 3), np.uint8)
    in_hand = np.full((16, 24, 3), 200, np.uint8)  # shorter: padded at the bottom
    return [media.compose({"fixed": fixed + 10 * i, "in_hand": in_hand}, f"t={i}") for i in range(n)]


def test_cameras_are_side_by_side_under_the_caption() -> None:
    frame = frames(1)[0]
    assert frame.shape == (media.CAPTION_HEIGHT + 20, 30 + 24, 3)
    below = frame[media.CAPTION_HEIGHT :]
    assert (below[:16, 30:] == 200).all() and (below[16:, 30:] == 0).all()  # in_hand, then padding
    assert frame[: media.CAPTION_HEIGHT].max() > 200  # the caption: white text on black


def test_gif_without_ffmpeg(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(media, "mp4_available", lambda: False)
    data, suffix = media.encode_video(frames(), fps=5)
    assert suffix == ".gif"
    with Image.open(io.BytesIO(data)) as gif:
        assert gif.n_frames == 4 and gif.size == (54, media.CAPTION_HEIGHT + 20)
        assert gif.info["duration"] == 200 and gif.info["loop"] == 0
    with pytest.raises(ValueError, match="at least one frame"):
        media.encode_video([], fps=5)


@pytest.mark.skipif(importlib.util.find_spec("imageio_ffmpeg") is None, reason="imageio-ffmpeg not installed")
def test_mp4_with_ffmpeg() -> None:
    import imageio.v3 as iio

    data, suffix = media.encode_video(frames(), fps=5)
    assert suffix == ".mp4"
    video = iio.imread(data, extension=".mp4")
    assert video.shape == (4, 48, 64, 3)  # padded to 16 x 16 macro blocks
