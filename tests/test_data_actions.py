"""Pose math and the action codec (cage/data/actions.py)."""

import math

import pytest
import torch

from cage.data.actions import (
    ActionCodec,
    change_frame,
    invert_pose,
    matrix_to_pose10,
    matrix_to_rot6d,
    pose10_to_matrix,
    rot6d_to_matrix,
)
from cage.data.windows import chunk_reach
from tests.conftest import random_rotations

LOW, HIGH, WIDTH_MAX = (0.2, -0.4, 0.0), (0.8, 0.4, 0.4), 0.1


def random_poses(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    """(*shape, 10) poses inside the box, float32."""
    n = int(torch.tensor(shape).prod())
    low, high = torch.tensor(LOW), torch.tensor(HIGH)
    xyz = low + (high - low) * torch.rand(n, 3, generator=generator)
    rot6d = matrix_to_rot6d(random_rotations(n, generator)).float()
    width = WIDTH_MAX * torch.rand(n, 1, generator=generator)
    return torch.cat([xyz, rot6d, width], -1).reshape(*shape, 10)


def test_rot6d_round_trip_on_random_rotations():
    rotations = random_rotations(256, torch.Generator().manual_seed(0))
    assert torch.allclose(
        rotations @ rotations.transpose(-1, -2), torch.eye(3, dtype=torch.float64), atol=1e-12
    )
    recovered = rot6d_to_matrix(matrix_to_rot6d(rotations))
    assert torch.allclose(recovered, rotations, atol=1e-12)


def test_rot6d_to_matrix_orthonormalizes_noisy_input():
    generator = torch.Generator().manual_seed(1)
    noisy = matrix_to_rot6d(random_rotations(64, generator)) + 0.05 * torch.randn(
        64, 6, generator=generator, dtype=torch.float64
    )
    rotations = rot6d_to_matrix(noisy)
    assert torch.allclose(
        rotations @ rotations.transpose(-1, -2), torch.eye(3, dtype=torch.float64), atol=1e-12
    )
    assert torch.allclose(torch.linalg.det(rotations), torch.ones(64, dtype=torch.float64), atol=1e-12)
    # Gram-Schmidt keeps the direction of the first row.
    assert torch.allclose(rotations[:, 0], torch.nn.functional.normalize(noisy[:, :3]), atol=1e-12)


def test_pose10_matrix_round_trip_and_inverse():
    poses = random_poses((32,), torch.Generator().manual_seed(2))
    matrix, width = pose10_to_matrix(poses)
    assert torch.allclose(matrix_to_pose10(matrix, width), poses, atol=1e-6)
    assert torch.allclose(invert_pose(matrix) @ matrix, torch.eye(4).expand(32, 4, 4), atol=1e-5)


@pytest.mark.parametrize("representation", ["relative", "absolute", "relative_normalized"])
def test_codec_round_trip(representation):
    generator = torch.Generator().manual_seed(3)
    codec = ActionCodec(representation, LOW, HIGH, WIDTH_MAX)
    poses = random_poses((8, 20), generator)  # (B, T_a, 10)
    reference, _ = pose10_to_matrix(random_poses((8,), generator))  # (B, 4, 4)
    encoded = codec.encode(poses, reference)
    assert encoded.shape == poses.shape
    assert torch.allclose(codec.decode(encoded, reference), poses, atol=1e-5)


@pytest.mark.parametrize("representation", ["relative", "absolute"])
def test_pose_math_stays_float32_inside_a_bf16_autocast_region(representation):
    """Validation under a bf16-mixed trainer decodes in autocast: its errors must not round to ~4 mm."""
    generator = torch.Generator().manual_seed(9)
    codec = ActionCodec(representation, LOW, HIGH, WIDTH_MAX)
    poses = random_poses((4, 20), generator)
    reference, _ = pose10_to_matrix(random_poses((4,), generator))
    transform, _ = pose10_to_matrix(random_poses((4,), generator))
    expected = (
        codec.encode(poses, reference),
        codec.decode(poses, reference),
        change_frame(transform, poses),
        invert_pose(reference),
    )
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = (
            codec.encode(poses, reference),
            codec.decode(poses, reference),
            change_frame(transform, poses),
            invert_pose(reference),
        )
        assert torch.is_autocast_enabled("cpu")  # the caller's region goes on after
    for got, want in zip(inside, expected, strict=True):
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, want, atol=1e-6, rtol=0)


def test_relative_encoding_of_the_reference_is_the_identity():
    codec = ActionCodec("relative", LOW, HIGH, WIDTH_MAX)
    pose = random_poses((5, 1), torch.Generator().manual_seed(4))  # (B, 1, 10)
    reference, width = pose10_to_matrix(pose[:, 0])
    encoded = codec.encode(pose, reference)[:, 0]
    assert torch.allclose(encoded[:, :3], torch.zeros(5, 3), atol=1e-6)
    assert torch.allclose(encoded[:, 3:9], torch.tensor([1.0, 0, 0, 0, 1, 0]).expand(5, 6), atol=1e-6)
    assert torch.allclose(encoded[:, 9], 2 * width / WIDTH_MAX - 1)


def test_absolute_encoding_maps_the_box_to_unit_range():
    codec = ActionCodec("absolute", LOW, HIGH, WIDTH_MAX)
    identity6d = [1.0, 0, 0, 0, 1, 0]
    corners = torch.tensor([[[*LOW, *identity6d, 0.0], [*HIGH, *identity6d, WIDTH_MAX]]])
    encoded = codec.encode(corners)
    assert torch.allclose(encoded[0, 0, [0, 1, 2, 9]], -torch.ones(4))
    assert torch.allclose(encoded[0, 1, [0, 1, 2, 9]], torch.ones(4))


def test_relative_chunks_within_reach_stay_in_unit_range_whatever_the_reference_rotation():
    # DDIM clips its clean-sample estimates to [-1, 1]: a relative chunk must never need more, also when
    # the reference is turned so that an offset along one axis lands on another.
    generator = torch.Generator().manual_seed(5)
    reach = 0.3
    codec = ActionCodec("relative", LOW, HIGH, WIDTH_MAX, reach=reach)
    reference = torch.eye(4, dtype=torch.float64).repeat(256, 1, 1)
    reference[:, :3, :3] = random_rotations(256, generator)
    reference[:, :3, 3] = torch.tensor(LOW) + (torch.tensor(HIGH) - torch.tensor(LOW)) * torch.rand(
        256, 3, generator=generator, dtype=torch.float64
    )
    direction = torch.randn(256, 8, 3, generator=generator, dtype=torch.float64)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    length = reach * torch.rand(256, 8, 1, generator=generator, dtype=torch.float64)
    length[:, 0] = reach  # the longest move of the data
    pose = torch.eye(4, dtype=torch.float64).repeat(256, 8, 1, 1)
    pose[..., :3, :3] = random_rotations(256 * 8, generator).reshape(256, 8, 3, 3)
    pose[..., :3, 3] = reference[:, None, :3, 3] + length * direction
    xyz = codec.double().encode(matrix_to_pose10(pose, torch.zeros(256, 8)), reference)[..., :3]
    assert xyz.abs().max() <= 1.0
    assert torch.allclose(xyz[:, 0].norm(dim=-1), torch.ones(256, dtype=torch.float64))  # reach -> 1


def test_the_data_reach_per_axis_fills_the_unit_range_whatever_the_references_rotations():
    # Chunks whose references point every way (a real robot's tool is not always top-down): the offsets
    # `chunk_reach` measures in each reference's frame are the ones the codec divides, so every target
    # stays in [-1, 1] and each axis reaches 1: no part of DDIM's range is clipped or left unused.
    generator = torch.Generator().manual_seed(3)
    rotations = random_rotations(64, generator)
    path = torch.cumsum(0.02 * torch.randn(64, 3, generator=generator, dtype=torch.float64), dim=0)
    pose = torch.eye(4, dtype=torch.float64).repeat(64, 1, 1)
    pose[:, :3, :3], pose[:, :3, 3] = rotations, path + 0.5
    proprio = matrix_to_pose10(pose, torch.full((64,), 0.05, dtype=torch.float64))  # (64, 10)
    action = torch.roll(proprio, -2, dims=0)  # the command leads the measurement
    reach = chunk_reach(proprio.numpy(), action.numpy(), action_horizon=8)
    assert reach.shape == (3,) and len(set(reach.round(6))) == 3  # one value per axis
    codec = ActionCodec("relative", LOW, HIGH, WIDTH_MAX, reach=reach.tolist()).double()
    rows = torch.clamp(torch.arange(64)[:, None] + torch.arange(8), max=63)  # the windows' chunks
    reference, _ = pose10_to_matrix(proprio)
    xyz = codec.encode(action[rows], reference)[..., :3]  # (64, 8, 3)
    assert torch.allclose(xyz.abs().amax(dim=(0, 1)), torch.ones(3, dtype=torch.float64))
    assert torch.allclose(
        codec.decode(codec.encode(action[rows], reference), reference), action[rows], atol=1e-9
    )


def test_one_reach_value_applies_to_every_axis_and_a_bad_one_is_refused():
    assert ActionCodec("relative", LOW, HIGH, WIDTH_MAX, reach=0.3).reach.tolist() == pytest.approx([0.3] * 3)
    assert ActionCodec("relative", LOW, HIGH, WIDTH_MAX, reach=[0.1, 0.2, 0.3]).bounds()["xyz_scale"] == (
        pytest.approx([10.0, 5.0, 1 / 0.3])
    )
    for bad in ([0.1, 0.2], [0.1, -0.2, 0.3]):
        with pytest.raises(ValueError, match="reach must be one or 3 values > 0"):
            ActionCodec("relative", LOW, HIGH, WIDTH_MAX, reach=bad)


def test_default_reach_is_the_box_diagonal_so_any_move_inside_the_box_stays_in_unit_range():
    codec = ActionCodec("relative", LOW, HIGH, WIDTH_MAX)
    assert codec.reach.tolist() == pytest.approx([math.dist(LOW, HIGH)] * 3)
    # The official scale (box extent per axis) fails here: a move across x (0.6 m) turned onto z (0.4 m).
    reference, _ = pose10_to_matrix(torch.tensor([[*LOW, 0.0, 0, 1, 0, 1, 0, 0.0]]))  # tool z along base x
    across = codec.encode(torch.tensor([[[HIGH[0], LOW[1], LOW[2], 0.0, 0, 1, 0, 1, 0, 0.0]]]), reference)
    assert across[0, 0, 2] * math.dist(LOW, HIGH) == pytest.approx(HIGH[0] - LOW[0], abs=1e-6)
    assert across[..., :3].abs().max() <= 1.0


def test_relative_normalized_is_the_official_rel():
    """xyz scaled to [0, 1] by the box first, then ``inv(base) @ pose`` (official get_normalized_actions)."""
    generator = torch.Generator().manual_seed(6)
    codec = ActionCodec("relative_normalized", LOW, HIGH, WIDTH_MAX).double()
    poses = random_poses((4, 6), generator).double()
    base = random_poses((4,), generator).double()
    low, high = torch.tensor(LOW, dtype=torch.float64), torch.tensor(HIGH, dtype=torch.float64)
    unit_pose, width = pose10_to_matrix(
        torch.cat([(poses[..., :3] - low) / (high - low), poses[..., 3:]], -1)
    )
    unit_base, _ = pose10_to_matrix(torch.cat([(base[..., :3] - low) / (high - low), base[..., 3:]], -1))
    relative = invert_pose(unit_base)[:, None] @ unit_pose
    expected = torch.cat(
        [relative[..., :3, 3], matrix_to_rot6d(relative[..., :3, :3]), 2 * width[..., None] / WIDTH_MAX - 1],
        -1,
    )
    reference, _ = pose10_to_matrix(base)
    assert torch.allclose(codec.encode(poses, reference), expected, atol=1e-9)


def test_codec_rejects_bad_input():
    codec = ActionCodec("relative", LOW, HIGH, WIDTH_MAX)
    with pytest.raises(ValueError, match="reference"):
        codec.encode(torch.zeros(1, 2, 10))
    with pytest.raises(ValueError, match="10-D"):
        codec.encode(torch.zeros(1, 2, 9), torch.eye(4)[None])
    with pytest.raises(ValueError, match="high > low"):
        ActionCodec("absolute", HIGH, LOW, WIDTH_MAX)
    with pytest.raises(ValueError, match="reach must be one or 3 values > 0"):
        ActionCodec("relative", LOW, HIGH, WIDTH_MAX, reach=0.0)
