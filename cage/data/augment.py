"""Image preprocessing (shared by training and inference) and training augmentation.

Preprocessing follows the official CAGE code: centre-crop each frame to a square, resize it to
``resize_size`` (256 for a 224 encoder, i.e. 224 / 0.875), then crop ``image_size``. The random part of
training (colour jitter, the geometric augmentation of fixed cameras) uses torchvision's v2 transforms
themselves, run under a private, seeded RNG state: the semantics are torchvision's, and a sample's
augmentation depends only on its seed, not on which rank or worker produced it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Literal

import numpy as np
import torch
from torchvision.transforms import v2
from torchvision.transforms.v2 import functional as F

FrameResize = Literal["square_first", "shorter_side"]


def _to_chw(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 (N, H, W, 3), numpy or tensor -> uint8 (N, 3, H, W) tensor."""
    if isinstance(frames, np.ndarray):
        # Decoded arrays are often read-only views, which torch.from_numpy warns about: copy those.
        frames = torch.from_numpy(frames if frames.flags.writeable else frames.copy())
    if frames.dtype != torch.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"expected uint8 frames (N, H, W, 3), got {frames.dtype} {tuple(frames.shape)}")
    return frames.permute(0, 3, 1, 2)


def center_crop(x: torch.Tensor, size: int) -> torch.Tensor:
    """Crop the central ``size`` x ``size`` square.

    Args:
        x: (..., H, W) with H, W >= size.
        size: side of the crop.

    Returns:
        (..., size, size).
    """
    height, width = x.shape[-2:]
    if height < size or width < size:
        raise ValueError(f"cannot centre-crop {size}x{size} from an image of {height}x{width}")
    return F.center_crop(x, [size, size])


def preprocess_chw(frames: torch.Tensor, resize_size: int) -> torch.Tensor:
    """Centre square crop, then antialiased resize.

    Args:
        frames: uint8 (N, 3, H, W).
        resize_size: R, side of the output.

    Returns:
        uint8 (N, 3, R, R).
    """
    side = min(frames.shape[-2:])
    square = center_crop(frames, side)
    if side == resize_size:
        return square.contiguous()
    return F.resize(square, [resize_size, resize_size], antialias=True)


def preprocess_frames(frames: np.ndarray | torch.Tensor, resize_size: int) -> torch.Tensor:
    """Camera frames -> the stored training resolution (centre square crop, antialiased resize).

    Args:
        frames: uint8 (N, H, W, 3) RGB, numpy or tensor.
        resize_size: R, side of the output (``DataSpec.resize_size``).

    Returns:
        uint8 (N, 3, R, R).
    """
    return preprocess_chw(_to_chw(frames), resize_size)


def eval_transform(
    frames: np.ndarray | torch.Tensor,
    image_size: int,
    resize_size: int,
    frame_resize: FrameResize = "square_first",
) -> torch.Tensor:
    """What a policy sees outside training: preprocess, then the central ``image_size`` crop.

    Used for validation batches and at inference, so that both see exactly the training geometry.

    Args:
        frames: uint8 (N, H, W, 3) RGB, numpy or tensor.
        image_size: S, the encoder's input side.
        resize_size: R >= S.
        frame_resize: "square_first" (`preprocess_frames`, the training geometry) or "shorter_side": the
            shorter side resized to R and the S crop taken from the whole frame, as the official CAGE
            inference does (``Resize(256)``, ``CenterCrop(224)``). The same region of a non-square frame,
            interpolated from another grid.

    Returns:
        uint8 (N, 3, S, S).
    """
    if frame_resize == "shorter_side":
        return center_crop(F.resize(_to_chw(frames), resize_size, antialias=True), image_size)
    return center_crop(preprocess_frames(frames, resize_size), image_size)


def eval_crop_source_pixels(
    height: int, width: int, image_size: int, resize_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each pixel of the `eval_transform` crop comes from in the full-resolution frame.

    The geometry of `preprocess_chw` + `center_crop` (torchvision's crop anchors, pixel centres of the
    resize at ``(i + 0.5) * scale - 0.5``), so that per-pixel data of the full frame (e.g. depth) can be
    read at exactly the pixels the policy sees.

    Args:
        height: H of the full frame.
        width: W of the full frame.
        image_size: S, the side of the crop.
        resize_size: R, the side the centre square is resized to before cropping.

    Returns:
        float32 (S,) row and (S,) column coordinates in the full frame (pixel centres at integers).
    """
    side = min(height, width)
    if resize_size < image_size:
        raise ValueError(f"resize_size must be >= image_size, got {resize_size=} {image_size=}")
    crop = int(round((resize_size - image_size) / 2.0))
    square = (torch.arange(image_size, dtype=torch.float32) + crop + 0.5) * (side / resize_size) - 0.5

    def anchor(extent: int) -> int:
        return int(round((extent - side) / 2.0))

    return square + anchor(height), square + anchor(width)


class Augmenter:
    """Training augmentation of one sample's images.

    - Geometric (cameras in ``geometric_cameras`` only, as the official code does for the fixed
      camera): ``RandomPerspective(distortion_scale=0.2, p=0.5)`` then
      ``RandomResizedCrop(image_size, scale=(0.6, 1.0), ratio=(1, 1))``, one draw per camera shared by
      its T_o frames. Other cameras get the central crop.
    - Colour: ``RandomApply([ColorJitter(0.4, 0.4, 0.2, hue)], p)``, ONE draw per sample applied to
      all cameras and all T_o frames together ("same params as dinov2" in the official code).

    Args:
        image_size: S, side of the output crops.
        color_jitter: apply the colour jitter.
        hue: the jitter's hue range, in [0, 0.5] (0.1 officially; 0 leaves hue alone).
        geometric_cameras: cameras that get the geometric augmentation.
        jitter_p: probability that the colour jitter is applied to a sample (0.8 officially).
    """

    def __init__(
        self,
        image_size: int,
        color_jitter: bool = True,
        hue: float = 0.1,
        geometric_cameras: Iterable[str] = (),
        jitter_p: float = 0.8,
    ) -> None:
        self.image_size = image_size
        self.geometric_cameras = frozenset(geometric_cameras)
        self.color = (
            v2.RandomApply(
                [v2.ColorJitter(brightness=0.4, contrast=0.4, saturation=0.2, hue=hue)], p=jitter_p
            )
            if color_jitter
            else None
        )
        self.geometric = v2.Compose(
            [
                v2.RandomPerspective(distortion_scale=0.2, p=0.5),
                v2.RandomResizedCrop(image_size, scale=(0.6, 1.0), ratio=(1.0, 1.0), antialias=True),
            ]
        )

    def __call__(self, images: Mapping[str, torch.Tensor], seed: int) -> dict[str, torch.Tensor]:
        """Augment one sample.

        Args:
            images: camera -> uint8 (T_o, 3, R, R).
            seed: the sample's seed; the same seed gives the same augmentation.

        Returns:
            camera -> uint8 (T_o, 3, S, S).
        """
        # v2 transforms draw from torch's global CPU RNG; fork it so that a sample's draw depends only on
        # its seed and the caller's RNG stream is left untouched. (torch.manual_seed would also queue a
        # lazy CUDA seeding, with a stack trace captured per call.)
        with torch.random.fork_rng(devices=[]):
            torch.default_generator.manual_seed(seed)
            out = {
                camera: self.geometric(x)
                if camera in self.geometric_cameras
                else center_crop(x, self.image_size)
                for camera, x in images.items()
            }
            if self.color is None:
                return out
            # One call on all cameras and frames stacked (N_cam * T_o, 3, S, S): v2 draws the parameters
            # once per call, so every image of the sample gets the same jitter.
            jittered = self.color(torch.cat(list(out.values())))
        return dict(zip(out, jittered.split([x.shape[0] for x in out.values()]), strict=True))

    def augment_batch(
        self, images: Mapping[str, torch.Tensor], seeds: Sequence[int]
    ) -> dict[str, torch.Tensor]:
        """Augment a collated batch where it lies (e.g. on the GPU): each sample as `__call__` with its seed.

        Args:
            images: camera -> uint8 (B, T_o, 3, R, R).
            seeds: the B samples' seeds.

        Returns:
            camera -> uint8 (B, T_o, 3, S, S), equal to augmenting each sample in the loader.
        """
        if any(len(x) != len(seeds) for x in images.values()):
            shapes = {camera: tuple(x.shape) for camera, x in images.items()}
            raise ValueError(f"need one seed per sample: {len(seeds)} seeds for images {shapes}")
        samples = [self({c: x[i] for c, x in images.items()}, seed) for i, seed in enumerate(seeds)]
        return {camera: torch.stack([s[camera] for s in samples]) for camera in images}


def sample_seed(*parts: int) -> int:
    """A well-mixed 63-bit seed from non-negative integers, e.g. (seed, epoch, episode, frame)."""
    return int(np.random.SeedSequence(list(parts)).generate_state(2, np.uint64)[0] >> np.uint64(1))
