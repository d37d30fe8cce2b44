"""RISE-lite point-cloud encoder in pure PyTorch (no MinkowskiEngine): depth -> points -> sparse tokens.

RISE (Wang et al. 2024, `policy/tokenizer.py`) voxelizes the cloud at 5 mm and runs a sparse ResNet14 with
a total stride of 32, so that one token covers a ~16 cm cell. Here the same geometry is built from
`torch.unique` and scatter-max pooling (REFERENCE.md section 2, "RISE-lite"):

1. points outside the workspace box (camera frame) or without depth are dropped;
2. 5 mm voxels average their points (Open3D's ``voxel_down_sample``), a per-voxel MLP lifts xyz + RGB;
3. each level groups the cells of the previous one into cells ``stride`` times larger (2, 4, 8, 16 cm by
   default), runs a residual MLP on (features, offset of the child in its parent cell) and max-pools;
4. the 16 cm cells are the tokens: at most ``max_tokens`` per cloud, with RISE's 3-D sinusoidal
   positional encoding of their centroid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from cage.nn.embeddings import sinusoidal_position_encoding_3d
from cage.utils import float32_math

# RISE's positional encoding covers [-max_pos / 2, max_pos / 2) voxels (+-2 m at 5 mm) around the camera.
RISE_MAX_POSITION = 800


@float32_math
def backproject_depth(
    depth: torch.Tensor, intrinsics: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor
) -> torch.Tensor:
    """Camera-frame 3-D points of the pixels (rows x cols) of depth images (nearest pixel, no interpolation).

    Args:
        depth: (B, H, W) metric depth along the optical axis (0 or non-finite: no measurement).
        intrinsics: (B, 3, 3) pinhole matrices of the full-resolution images.
        rows: (S_r,) row coordinates in the full image (e.g. from `eval_crop_source_pixels`).
        cols: (S_c,) column coordinates.

    Returns:
        (B, S_r, S_c, 3) points ``z * K^-1 (u, v, 1)`` in metres; z as read from ``depth``.
    """
    if depth.dim() != 3 or intrinsics.shape != (depth.shape[0], 3, 3):
        raise ValueError(
            f"need depth (B, H, W) and intrinsics (B, 3, 3), "
            f"got {tuple(depth.shape)} and {tuple(intrinsics.shape)}"
        )
    height, width = depth.shape[-2:]
    r = rows.round().long().clamp(0, height - 1).to(depth.device)
    c = cols.round().long().clamp(0, width - 1).to(depth.device)
    z = depth[:, r][:, :, c].float()  # (B, S_r, S_c)
    v, u = torch.meshgrid(r.float(), c.float(), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (S_r, S_c, 3)
    rays = torch.einsum("bij,rcj->brci", torch.linalg.inv(intrinsics.float()), pixels)
    return rays * z[..., None]


@float32_math
def random_rigid_motions(
    centres: torch.Tensor,
    max_translation: float,
    max_rotation: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """RISE's spatial augmentation: a random rigid motion per cloud, a rotation about a centre and a shift.

    Args:
        centres: (B, 3) the point each rotation is about (RISE: the centroid of the cropped cloud).
        max_translation: metres; the shift is uniform in [-max, max] on each axis (RISE: 0.2).
        max_rotation: degrees; the angles about x, y and z are uniform in [-max, max], composed
            ``R = Rz Ry Rx`` (RISE: 30).
        generator: a CPU generator to draw from; None: torch's default one.

    Returns:
        (B, 4, 4) transforms ``p -> R (p - c) + c + t``, on the centres' device.
    """
    if max_translation < 0 or max_rotation < 0:
        raise ValueError(f"need ranges >= 0, got {max_translation=} {max_rotation=}")
    # Drawn on the CPU: the same draws on every device.
    draws = torch.rand(centres.shape[0], 6, generator=generator).to(centres.device) * 2 - 1
    shift = draws[:, :3] * max_translation
    angles = torch.deg2rad(draws[:, 3:] * max_rotation)
    cos, sin = angles.cos(), angles.sin()
    one, zero = torch.ones_like(cos[:, 0]), torch.zeros_like(cos[:, 0])

    def about(axis: int, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:  # (B, 3, 3)
        rows = {
            0: [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            1: [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            2: [[c, -s, zero], [s, c, zero], [zero, zero, one]],
        }[axis]
        return torch.stack([torch.stack(row, -1) for row in rows], -2)

    rotation = (
        about(2, cos[:, 2], sin[:, 2]) @ about(1, cos[:, 1], sin[:, 1]) @ about(0, cos[:, 0], sin[:, 0])
    )
    centres = centres.float()
    motion = torch.eye(4, device=centres.device).repeat(centres.shape[0], 1, 1)
    motion[:, :3, :3] = rotation
    motion[:, :3, 3] = centres + shift - torch.einsum("bij,bj->bi", rotation, centres)
    return motion


class PointTokens(NamedTuple):
    """Tokens of a batch of clouds, padded to the largest count N.

    Attributes:
        features: (B, N, D) token features (zeros where padded).
        positions: (B, N, 3) token centroids in metres, in the cloud's frame.
        position_embedding: (B, N, D) sinusoidal encoding of the positions.
        padding_mask: (B, N) bool, True where padded. A cloud without any point in the workspace gets one
            unmasked zero token, so that attention over it stays defined.
    """

    features: torch.Tensor
    positions: torch.Tensor
    position_embedding: torch.Tensor
    padding_mask: torch.Tensor


class _Cells(NamedTuple):
    """Occupied cells of one level, over the whole batch (M cells)."""

    batch: torch.Tensor  # (M,) cloud index
    coords: torch.Tensor  # (M, 3) integer cell coordinates in the level's grid
    centroid: torch.Tensor  # (M, 3) mean of the cell's points, metres
    count: torch.Tensor  # (M,) points in the cell


def _group(
    batch: torch.Tensor, coords: torch.Tensor, grid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ids of the distinct (batch, cell) pairs: (K,) inverse index into the unique cells, (U,) first member.

    ``grid`` (3,) bounds the integer coordinates, so each pair packs into one int64 key.
    """
    key = ((batch * grid[0] + coords[:, 0]) * grid[1] + coords[:, 1]) * grid[2] + coords[:, 2]
    unique, inverse = torch.unique(key, return_inverse=True)
    first = torch.full((len(unique),), len(key), dtype=torch.long, device=key.device)
    first.scatter_reduce_(0, inverse, torch.arange(len(key), device=key.device), "amin")
    return inverse, first


def _scatter_sum(src: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    out = torch.zeros(size, *src.shape[1:], dtype=src.dtype, device=src.device)
    return out.index_add_(0, index, src)


def _scatter_max(src: torch.Tensor, index: torch.Tensor, size: int) -> torch.Tensor:
    out = torch.zeros(size, src.shape[1], dtype=src.dtype, device=src.device)
    return out.scatter_reduce_(0, index[:, None].expand_as(src), src, "amax", include_self=False)


class _ResidualPointMLP(nn.Module):
    """(features, 3-D offset) -> Linear -> LayerNorm -> ReLU -> Linear, plus a linear shortcut of features."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_channels + 3, out_channels),
            nn.LayerNorm(out_channels),
            nn.ReLU(),
            nn.Linear(out_channels, out_channels),
        )
        self.shortcut = nn.Linear(in_channels, out_channels) if in_channels != out_channels else nn.Identity()
        self.act = nn.ReLU()

    def forward(self, features: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """(K, C_in), (K, 3) -> (K, C_out)."""
        offsets = offsets.to(features.dtype)
        return self.act(self.mlp(torch.cat([features, offsets], dim=-1)) + self.shortcut(features))


class PointCloudEncoder(nn.Module):
    """Coloured point clouds -> at most ``max_tokens`` tokens per cloud with 3-D positional encodings.

    Args:
        out_dim: Token width D (512 in RISE).
        workspace_low: (x, y, z) lower corner of the crop box in the cloud's frame, metres (RISE:
            (-0.5, -0.5, 0) in the camera frame).
        workspace_high: (x, y, z) upper corner (RISE: (0.5, 0.5, 1.0)).
        voxel_size: Side of the first-level voxels in metres (RISE: 0.005).
        strides: Cell-size factor of each pooling level over the previous one; the product is the token
            cell in voxels (default 4 * 2 * 2 * 2 = 32, RISE's total stride: 16 cm cells).
        channels: Feature width after each pooling level.
        stem_channels: Hidden and output width of the per-voxel MLP on (xyz, rgb).
        max_tokens: Most tokens per cloud (RISE: 100); the most populated cells are kept.
    """

    def __init__(
        self,
        out_dim: int = 512,
        workspace_low: Sequence[float] = (-0.5, -0.5, 0.0),
        workspace_high: Sequence[float] = (0.5, 0.5, 1.0),
        voxel_size: float = 0.005,
        strides: Sequence[int] = (4, 2, 2, 2),
        channels: Sequence[int] = (128, 256, 512, 512),
        stem_channels: Sequence[int] = (64, 128),
        max_tokens: int = 100,
    ):
        super().__init__()
        low, high = [float(v) for v in workspace_low], [float(v) for v in workspace_high]
        if len(low) != 3 or len(high) != 3 or not all(h > lo for lo, h in zip(low, high, strict=True)):
            raise ValueError(f"workspace box needs 3-D corners with high > low, got {low=} {high=}")
        if voxel_size <= 0 or max_tokens < 1 or out_dim <= 0:
            raise ValueError(f"need positive sizes, got {voxel_size=} {max_tokens=} {out_dim=}")
        if not strides or len(strides) != len(channels) or any(s < 1 for s in strides):
            raise ValueError(f"need one stride >= 1 per level, got {strides=} for {channels=}")
        if len(stem_channels) != 2:
            raise ValueError(f"stem_channels is (hidden, out), got {stem_channels=}")
        self.voxel_size, self.strides, self.max_tokens = float(voxel_size), tuple(strides), max_tokens
        self.register_buffer("workspace_low", torch.tensor(low), persistent=False)
        self.register_buffer("workspace_high", torch.tensor(high), persistent=False)
        # 6 = xyz (metres) + ImageNet-normalized RGB, RISE's point features.
        self.stem = nn.Sequential(
            nn.Linear(6, stem_channels[0]),
            nn.LayerNorm(stem_channels[0]),
            nn.ReLU(),
            nn.Linear(stem_channels[0], stem_channels[1]),
        )
        widths = (stem_channels[1], *channels)
        self.levels = nn.ModuleList(
            _ResidualPointMLP(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.out_proj = nn.Linear(channels[-1], out_dim)  # RISE: the final 1x1 conv 512 -> 512
        self.out_dim = out_dim

    def in_workspace(self, xyz: torch.Tensor) -> torch.Tensor:
        """(..., 3) points -> (...) bool: inside the workspace box (RISE crops the voxel centroids instead:
        nearly the same points)."""
        return (xyz >= self.workspace_low).all(-1) & (xyz < self.workspace_high).all(-1)

    def forward(
        self, xyz: torch.Tensor, rgb: torch.Tensor, valid: torch.Tensor, crop: bool = True
    ) -> PointTokens:
        """Tokenize a batch of clouds.

        Args:
            xyz: (B, P, 3) points in metres.
            rgb: (B, P, 3) ImageNet-normalized colours.
            valid: (B, P) bool, False for points without a measurement.
            crop: drop the points outside the workspace box. False for a cloud cropped before it was moved
                (RISE's spatial augmentation: `random_rigid_motions`), whose points may lie outside.

        Returns:
            `PointTokens` with N = the largest token count in the batch (at most ``max_tokens``).
        """
        num_clouds = xyz.shape[0]
        # 1. Crop to the workspace box.
        xyz = xyz.float()
        keep = valid & torch.isfinite(xyz).all(-1)
        if crop:
            keep &= self.in_workspace(xyz)
        batch, point = keep.nonzero(as_tuple=True)
        points, colours = xyz[batch, point], rgb[batch, point].float()  # (K, 3)

        # 2. Voxels: floor on the grid-relative coordinates. RISE truncates xyz / voxel towards zero, which
        #    makes the voxels around each axis's zero twice as wide; box-aligned floors avoid that.
        low, grid = self._voxel_grid(points)
        coords = ((points - low) / self.voxel_size).floor().long().clamp(min=0)
        coords = torch.minimum(coords, grid - 1)
        voxel_of, first = _group(batch, coords, grid)
        count = _scatter_sum(torch.ones_like(batch), voxel_of, len(first))  # points per voxel (int64)
        mean = _scatter_sum(torch.cat([points, colours], -1), voxel_of, len(first)) / count[:, None]
        cells = _Cells(batch[first], coords[first], mean[:, :3], count)
        features = self.stem(mean)  # (M_0, C_0): the averaged points, as Open3D's voxel_down_sample

        # 3. Levels: group cells, MLP on (features, offset in the parent cell), max-pool into the parent.
        cell_size, size_in_voxels = self.voxel_size, 1
        for stride, level in zip(self.strides, self.levels, strict=True):
            size_in_voxels, cell_size = size_in_voxels * stride, cell_size * stride
            parent_grid = torch.div(grid + size_in_voxels - 1, size_in_voxels, rounding_mode="floor")
            parent_coords = torch.div(cells.coords, stride, rounding_mode="floor")
            parent_of, first = _group(cells.batch, parent_coords, parent_grid)
            count = _scatter_sum(cells.count, parent_of, len(first))
            centroid = _scatter_sum(cells.centroid * cells.count[:, None], parent_of, len(first))
            centroid = centroid / count[:, None]
            centre = low + (parent_coords.float() + 0.5) * cell_size  # parent cell centre of each child
            features = _scatter_max(
                level(features, (cells.centroid - centre) / cell_size), parent_of, len(first)
            )
            cells = _Cells(cells.batch[first], parent_coords[first], centroid, count)

        # 4. Tokens: the most populated cells of each cloud, padded to the batch's largest count.
        return self._tokens(cells, self.out_proj(features), num_clouds, len(points))

    def _voxel_grid(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower corner (3,) and extent in voxels (3,) of the grid the (K, 3) points are voxelized on.

        The workspace box, grown by whole token cells on the sides where points lie outside it (an uncropped,
        moved cloud), so that every level's cells partition space as they do inside the box.
        """
        low, high = self.workspace_low, self.workspace_high
        if len(points):
            token_cell = self.voxel_size * math.prod(self.strides)
            below = torch.ceil((low - points.min(0).values) / token_cell).clamp(min=0)
            above = torch.ceil((points.max(0).values - high) / token_cell).clamp(min=0)
            low, high = low - below * token_cell, high + above * token_cell
        return low, torch.ceil((high - low) / self.voxel_size).long()

    def _tokens(self, cells: _Cells, features: torch.Tensor, num_clouds: int, num_points: int) -> PointTokens:
        """Keep each cloud's ``max_tokens`` most populated cells (M cells, (M, D) features) and pad."""
        device = features.device
        # Sort by (cloud, count descending), stably; a cell's rank is its position within its cloud's run.
        order = torch.argsort(cells.batch * (num_points + 1) - cells.count, stable=True)
        batch = cells.batch[order]
        per_cloud = torch.bincount(batch, minlength=num_clouds)
        starts = torch.cumsum(per_cloud, 0) - per_cloud
        rank = torch.arange(len(order), device=device) - starts[batch]
        kept = rank < self.max_tokens
        order, batch, rank = order[kept], batch[kept], rank[kept]
        num_tokens = int(per_cloud.clamp(max=self.max_tokens).max()) if len(per_cloud) else 0
        num_tokens = max(num_tokens, 1)
        tokens = features.new_zeros(num_clouds, num_tokens, features.shape[-1])
        positions = torch.zeros(num_clouds, num_tokens, 3, device=device)
        padding = torch.ones(num_clouds, num_tokens, dtype=torch.bool, device=device)
        tokens[batch, rank] = features[order]
        positions[batch, rank] = cells.centroid[order]
        padding[batch, rank] = False
        padding[per_cloud == 0, 0] = False  # an empty cloud: one zero token
        # RISE's encoding: voxel units, offset by max_pos / 2 and clamped to [0, max_pos - 1].
        voxels = (positions / self.voxel_size + RISE_MAX_POSITION // 2).clamp(0, RISE_MAX_POSITION - 1)
        embedding = sinusoidal_position_encoding_3d(voxels, self.out_dim).to(tokens.dtype)
        return PointTokens(tokens, positions, embedding, padding)
