"""Procedural table textures: the backgrounds of the generalization levels.

Every texture is a deterministic function of its name (fixed seeds), tileable, and returned as uint8
(SIZE, SIZE, 3) RGB. The scene repeats one tile every `TILE_METRES` across the table. The paper's
backgrounds: the original green one (``green_felt``), a white leather-textured one (``white_leather``)
and a tablecloth with light and dark geometric patterns (``geometric_cloth``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

SIZE = 512  # texels per tile side
TILE_METRES = 0.5  # one tile covers 0.5 x 0.5 m of table


def _periodic_noise(rng: np.random.Generator, cells: int) -> np.ndarray:
    """Smooth tileable noise (SIZE, SIZE) in [0, 1]: a random (cells, cells) grid, bilinearly upsampled."""
    grid = rng.random((cells, cells))
    grid = np.concatenate([grid, grid[:1]], axis=0)
    grid = np.concatenate([grid, grid[:, :1]], axis=1)  # (cells + 1, cells + 1), wraps around
    coords = np.linspace(0.0, cells, SIZE, endpoint=False)
    rows = np.stack([np.interp(coords, np.arange(cells + 1), column) for column in grid.T], axis=1)
    return np.stack([np.interp(coords, np.arange(cells + 1), row) for row in rows])  # (SIZE, SIZE)


def _shade(base_rgb: tuple[float, float, float], shade: np.ndarray) -> np.ndarray:
    """Base colour (0-255) times a per-texel brightness (SIZE, SIZE) -> uint8 (SIZE, SIZE, 3)."""
    rgb = np.asarray(base_rgb, dtype=np.float64) * shade[..., None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


def green_felt() -> np.ndarray:
    """The training background: a green mat with a fine fibrous grain."""
    rng = np.random.default_rng(11)
    shade = 0.92 + 0.10 * _periodic_noise(rng, 128) + 0.04 * _periodic_noise(rng, 16)
    return _shade((58, 128, 72), shade)


def white_leather() -> np.ndarray:
    """White leather: a light surface with blotchy grain and thin darker creases."""
    rng = np.random.default_rng(12)
    grain = _periodic_noise(rng, 96)
    creases = np.abs(_periodic_noise(rng, 24) - 0.5) < 0.025  # thin level-set lines
    shade = 0.90 + 0.08 * grain + 0.03 * _periodic_noise(rng, 8) - 0.10 * creases
    return _shade((232, 228, 220), shade)


def geometric_cloth() -> np.ndarray:
    """A tablecloth of light and dark geometric shapes: diamonds in two tones over light stripes."""
    v, u = np.mgrid[0:SIZE, 0:SIZE] / SIZE * 8.0  # 8 pattern periods per tile
    diamond = (np.abs((u % 1.0) - 0.5) + np.abs((v % 1.0) - 0.5)) < 0.3
    dark_cell = (np.floor(u) + np.floor(v)) % 2 == 0
    stripe = ((u + v) * 2.0) % 1.0 < 0.15
    rgb = np.empty((SIZE, SIZE, 3))
    rgb[:] = (226, 220, 204)
    rgb[stripe] = (178, 170, 160)
    rgb[diamond & dark_cell] = (52, 50, 78)
    rgb[diamond & ~dark_cell] = (150, 64, 48)
    return rgb.astype(np.uint8)


def wood() -> np.ndarray:
    """Light wood: brown planks with wavy grain."""
    rng = np.random.default_rng(13)
    v, u = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    warp = _periodic_noise(rng, 6)
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (24 * v + 1.5 * warp))
    plank = np.floor(u * 4) % 2
    shade = 0.82 + 0.12 * grain + 0.06 * plank
    return _shade((176, 128, 84), shade)


def grey_checker() -> np.ndarray:
    """A neutral grey checkerboard with 5 cm squares."""
    v, u = np.mgrid[0:SIZE, 0:SIZE] * (TILE_METRES / SIZE / 0.05)
    checker = (np.floor(u) + np.floor(v)) % 2
    return _shade((200, 200, 200), 0.55 + 0.35 * checker)


TEXTURES: dict[str, Callable[[], np.ndarray]] = {
    "green_felt": green_felt,
    "white_leather": white_leather,
    "geometric_cloth": geometric_cloth,
    "wood": wood,
    "grey_checker": grey_checker,
}


def make_texture(name: str) -> np.ndarray:
    """The tile of texture ``name``: uint8 (SIZE, SIZE, 3)."""
    if name not in TEXTURES:
        raise ValueError(f"unknown texture {name!r}; valid textures: {', '.join(TEXTURES)}")
    return TEXTURES[name]()
