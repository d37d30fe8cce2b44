"""RISE-lite's point pipeline: crop geometry, back-projection, point tokens, 3-D encoding, readout."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cage.data.augment import eval_crop_source_pixels, eval_transform
from cage.data.sources.synthetic import synthetic_episodes
from cage.nn.detr import ReadoutTransformer
from cage.nn.embeddings import sinusoidal_position_encoding_3d
from cage.nn.points import PointCloudEncoder, backproject_depth, random_rigid_motions

TINY_ENCODER = dict(out_dim=16, strides=(4, 2, 2, 2), channels=(8, 8, 16, 16), stem_channels=(8, 8))


def test_crop_source_pixels_follow_the_eval_transform() -> None:
    """Frames whose pixels encode their own coordinates, through the real preprocessing."""
    height, width, size, resize = 32, 48, 36, 40
    rows, cols = np.mgrid[0:height, 0:width]
    frame = np.stack([cols * 5, rows * 7, np.zeros_like(rows)], axis=-1).astype(np.uint8)[None]
    crop = eval_transform(frame, size, resize)[0].float()  # (3, S, S)
    src_rows, src_cols = eval_crop_source_pixels(height, width, size, resize)
    inner = slice(2, size - 2)  # away from the resize's clamped borders
    torch.testing.assert_close(
        crop[0, inner, inner] / 5, src_cols[None, inner].expand(32, -1), atol=0.25, rtol=0
    )
    torch.testing.assert_close(
        crop[1, inner, inner] / 7, src_rows[inner, None].expand(-1, 32), atol=0.25, rtol=0
    )


def test_backprojected_synthetic_table_lies_on_the_table() -> None:
    episode = next(synthetic_episodes(1, frames_per_episode=2, image_size=32, seed=4))
    depth = torch.from_numpy(episode.depth["fixed"][:1].astype(np.float32) / 1000.0)  # (1, H, W)
    intrinsics = torch.tensor(episode.intrinsics["fixed"], dtype=torch.float32)[None]
    rows, cols = eval_crop_source_pixels(32, 32, image_size=24, resize_size=28)
    points = backproject_depth(depth, intrinsics, rows, cols).reshape(-1, 3)  # camera frame
    camera_to_base = torch.tensor(episode.extrinsics["fixed"], dtype=torch.float32)
    in_base = points @ camera_to_base[:3, :3].T + camera_to_base[:3, 3]
    on_table = in_base[:, 2].abs() < 2e-3  # depth is stored in whole millimetres
    assert on_table.float().mean() > 0.7  # most of the view is table (the rest: target, gripper)
    assert (in_base[:, 2] > -2e-3).all()  # nothing below the table


def blob(centre, count, spread=0.01, seed=0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.tensor(centre) + spread * torch.randn(count, 3, generator=generator)


def test_tokens_are_the_most_populated_cells_at_their_centroids() -> None:
    torch.manual_seed(0)
    encoder = PointCloudEncoder(**TINY_ENCODER, max_tokens=2)
    clusters = [
        blob([0.0, 0.0, 0.5], 300, seed=1),
        blob([0.3, 0.2, 0.7], 200, seed=2),
        blob([-0.3, 0.1, 0.4], 50),
    ]
    xyz = torch.cat(clusters)[None]
    tokens = encoder(xyz, torch.randn_like(xyz), torch.ones(1, len(xyz[0]), dtype=torch.bool))
    assert tokens.features.shape == (1, 2, 16) and not tokens.padding_mask.any()
    # The 16 cm cells of the two largest clusters (blobs of 1 cm spread mostly stay in one cell).
    for position, cluster in zip(tokens.positions[0], clusters[:2], strict=True):
        assert (position - cluster.mean(0)).norm() < 0.03
    assert tokens.position_embedding.shape == (1, 2, 16)


def test_tokens_ignore_point_order_and_points_outside_the_workspace() -> None:
    torch.manual_seed(0)
    encoder = PointCloudEncoder(**TINY_ENCODER)
    xyz = torch.cat([blob([0.0, 0.0, 0.5], 200, spread=0.1), blob([0.2, -0.2, 0.8], 100, spread=0.05)])[None]
    rgb, valid = torch.randn_like(xyz), torch.ones(1, xyz.shape[1], dtype=torch.bool)
    reference = encoder(xyz, rgb, valid)
    order = torch.randperm(xyz.shape[1])
    shuffled = encoder(xyz[:, order], rgb[:, order], valid[:, order])
    torch.testing.assert_close(shuffled.features, reference.features, atol=1e-5, rtol=1e-5)
    # Outside the box (behind the camera, beyond 1 m, sideways) or without depth: no effect.
    junk = torch.tensor([[0.0, 0.0, -0.2], [0.0, 0.0, 1.5], [0.9, 0.0, 0.5], [0.1, 0.1, 0.3]])[None]
    junk_valid = torch.tensor([[True, True, True, False]])
    padded = encoder(
        torch.cat([xyz, junk], 1),
        torch.cat([rgb, torch.randn_like(junk)], 1),
        torch.cat([valid, junk_valid], 1),
    )
    torch.testing.assert_close(padded.features, reference.features)


def test_an_uncropped_cloud_keeps_its_points_outside_the_box_in_their_own_cells() -> None:
    """A cloud cropped before it was moved (spatial augmentation) is voxelized on a grid grown to hold it."""
    torch.manual_seed(0)
    encoder = PointCloudEncoder(**TINY_ENCODER)
    # Blobs at the centres of 16 cm token cells (the box's grid from (-0.5, -0.5, 0)).
    inside = blob([0.06, 0.06, 0.56], 100, spread=0.005, seed=1)
    below = [
        blob([0.06, 0.06, -0.08], 60, spread=0.005, seed=2),
        blob([0.06, 0.06, -0.40], 40, spread=0.005, seed=3),
    ]
    xyz = torch.cat([inside, *below])[None]
    rgb, valid = torch.randn_like(xyz), torch.ones(1, xyz.shape[1], dtype=torch.bool)
    cropped = encoder(xyz, rgb, valid)
    assert (~cropped.padding_mask).sum() == 1
    tokens = encoder(xyz, rgb, valid, crop=False)
    # Three tokens at the three blobs, the two below the box apart (not merged into its bottom cells).
    assert (~tokens.padding_mask).sum() == 3
    for position, cluster in zip(tokens.positions[0], [inside, *below], strict=True):
        assert (position - cluster.mean(0)).norm() < 0.02
    # Inside the box, not cropping changes nothing: the grid is the box's.
    inside_only = encoder(inside[None], rgb[:, :100], valid[:, :100], crop=False)
    torch.testing.assert_close(
        inside_only.features, encoder(inside[None], rgb[:, :100], valid[:, :100]).features
    )


def test_random_rigid_motions_rotate_about_the_centre_within_the_ranges() -> None:
    centres = torch.randn(256, 3)
    motions = random_rigid_motions(centres, 0.2, 30.0, torch.Generator().manual_seed(0))
    rotation = motions[:, :3, :3]
    torch.testing.assert_close(
        rotation @ rotation.transpose(1, 2), torch.eye(3).expand(256, 3, 3), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(256), atol=1e-5, rtol=0)
    torch.testing.assert_close(motions[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(256, 4))
    # The centre only shifts, by at most 0.2 m per axis, and the shifts fill the range.
    shift = (motions[:, :3, :3] @ centres[..., None])[..., 0] + motions[:, :3, 3] - centres
    assert shift.abs().max() <= 0.2 + 1e-5 and shift.abs().max() > 0.18
    # R = Rz Ry Rx with each angle in [-30, 30] degrees, filling the range.
    angles = torch.stack(
        [
            torch.atan2(rotation[:, 2, 1], rotation[:, 2, 2]),
            torch.asin(-rotation[:, 2, 0]),
            torch.atan2(rotation[:, 1, 0], rotation[:, 0, 0]),
        ],
        -1,
    ).rad2deg()
    assert angles.abs().max() <= 30.0 + 1e-3 and (angles.abs().amax(0) > 27.0).all()
    # Seeded: the same draws; zero ranges: identities.
    torch.testing.assert_close(
        random_rigid_motions(centres, 0.2, 30.0, torch.Generator().manual_seed(0)), motions
    )
    torch.testing.assert_close(random_rigid_motions(centres, 0.0, 0.0), torch.eye(4).expand(256, 4, 4))
    with pytest.raises(ValueError, match="ranges"):
        random_rigid_motions(centres, -0.1, 30.0)


def test_batches_pad_and_an_empty_cloud_reads_out_without_nan() -> None:
    torch.manual_seed(0)
    encoder = PointCloudEncoder(**TINY_ENCODER)
    full = blob([0.0, 0.0, 0.5], 200, spread=0.2)
    xyz = torch.stack([full, full.clone().fill_(5.0)])  # the second cloud lies entirely outside the box
    tokens = encoder(xyz, torch.randn_like(xyz), torch.ones(2, 200, dtype=torch.bool))
    assert (~tokens.padding_mask[0]).sum() > 1 and (~tokens.padding_mask[1]).sum() == 1
    assert tokens.features[1].abs().sum() == 0
    readout = ReadoutTransformer(16, 2, 1, 1, 32, dropout=0.0)(
        tokens.features, tokens.position_embedding, tokens.padding_mask
    )
    assert readout.shape == (2, 1, 16) and torch.isfinite(readout).all()


def test_readout_ignores_padded_tokens() -> None:
    torch.manual_seed(0)
    transformer = ReadoutTransformer(16, 2, 2, 1, 32, dropout=0.0).eval()
    tokens, pos = torch.randn(1, 5, 16), torch.randn(1, 5, 16)
    mask = torch.tensor([[False, False, False, True, True]])
    out = transformer(tokens, pos, mask)
    tokens[:, 3:], pos[:, 3:] = 100.0, -3.0
    torch.testing.assert_close(transformer(tokens, pos, mask), out)
    assert not torch.allclose(transformer(tokens, pos, torch.zeros_like(mask)), out)


def test_position_encoding_splits_axes_as_rise() -> None:
    positions = torch.tensor([[400.0, 410.0, 733.0]])
    encoding = sinusoidal_position_encoding_3d(positions, 512)
    assert encoding.shape == (1, 512)
    # RISE: per axis n channels (170 / 170 / 172), pair k = (sin, cos) of p / 10000 ** (2k / n).
    for start, steps, p in ((0, 170, 400.0), (170, 170, 410.0), (340, 172, 733.0)):
        k = torch.arange(steps // 2, dtype=torch.float32)
        angle = p / 10000 ** (2 * k / steps)
        expected = torch.stack([angle.sin(), angle.cos()], dim=1).flatten()
        torch.testing.assert_close(
            encoding[0, start : start + steps], expected, atol=1e-4, rtol=0
        )  # float32 at ~700 rad
    with pytest.raises(ValueError, match="dim=4"):
        sinusoidal_position_encoding_3d(positions, 4)
