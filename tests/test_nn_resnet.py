"""Keypoint encoders: ResNets with GroupNorm and spatial softmax (Diffusion Policy), the small CNN."""

from __future__ import annotations

import pytest
import torch

from cage.nn.convnet import ConvNetEncoder, conv_trunk
from cage.nn.resnet import ResNetEncoder, SpatialSoftmax, resnet_trunk


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_resnet50_encoder_has_the_official_count_and_no_batchnorm() -> None:
    with torch.device("meta"):
        trunk = resnet_trunk("resnet50")
        encoder = ResNetEncoder(["fixed", "in_hand"], resnet="resnet50", out_dim=512)
    assert count(trunk) == 23_508_032
    assert count(encoder.poolers["fixed"]) == 524_544  # 1x1 conv 2048 -> 256 keypoints
    assert count(encoder) == 2 * 24_032_576  # one trunk and pooler per camera (REFERENCE.md section 4)
    norms = [m for m in encoder.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    assert norms == []
    for module in encoder.modules():
        if isinstance(module, torch.nn.GroupNorm):
            assert module.num_channels == 16 * module.num_groups  # DP: groups of 16 channels


def test_spatial_softmax_returns_the_expected_keypoint_positions() -> None:
    pool = SpatialSoftmax(in_channels=2, num_keypoints=2)
    with torch.no_grad():
        pool.keypoints.weight.copy_(torch.eye(2)[:, :, None, None] * 50.0)  # map k = channel k, sharpened
        pool.keypoints.bias.zero_()
    features = torch.zeros(1, 2, 5, 9)
    features[0, 0, 1, 6] = 1.0  # row 1 of 5, column 6 of 9
    features[0, 1, 4, 0] = 1.0
    x = torch.linspace(-1, 1, 9)
    y = torch.linspace(-1, 1, 5)
    expected = torch.tensor([[x[6], y[1], x[0], y[4]]])  # (x_1, y_1, x_2, y_2)
    torch.testing.assert_close(pool(features), expected, atol=1e-4, rtol=0)


def test_encoder_gives_one_token_per_camera_and_frame_and_trains() -> None:
    torch.manual_seed(0)
    encoder = ResNetEncoder(["fixed", "in_hand"], resnet="resnet18", out_dim=8)
    images = {c: torch.randint(0, 255, (1, 2, 3, 32, 32), dtype=torch.uint8) for c in ("fixed", "in_hand")}
    tokens = encoder(images)
    assert tokens.shape == (1, 2, 2, 1, 8)
    assert tokens.abs().max() <= 1.0  # expected coordinates in [-1, 1]
    tokens.square().sum().backward()
    assert all(p.grad is not None for p in encoder.parameters())
    with pytest.raises(ValueError, match="in_hand"):
        encoder({"fixed": images["fixed"]})
    with pytest.raises(ValueError, match="out_dim=7"):
        ResNetEncoder(["fixed"], resnet="resnet18", out_dim=7)


def test_keypoint_cnn_keeps_a_quarter_of_the_input_side_and_trains() -> None:
    torch.manual_seed(0)
    trunk = conv_trunk((8, 16, 16))
    assert trunk(torch.zeros(2, 3, 84, 84)).shape == (2, 16, 21, 21)  # keypoints over 21 x 21, not 3 x 3
    encoder = ConvNetEncoder(["fixed", "in_hand"], channels=(8, 16, 16), out_dim=12)
    images = {c: torch.randint(0, 255, (2, 3, 3, 32, 32), dtype=torch.uint8) for c in ("fixed", "in_hand")}
    tokens = encoder(images)
    assert tokens.shape == (2, 2, 3, 1, 12)
    assert tokens.abs().max() <= 1.0
    tokens.square().sum().backward()
    assert all(p.grad is not None for p in encoder.parameters())
    # Cameras have their own weights: the in-hand camera's frames do not move the fixed camera's tokens.
    other = {**images, "in_hand": torch.randint(0, 255, (2, 3, 3, 32, 32), dtype=torch.uint8)}
    torch.testing.assert_close(encoder(other)[:, 0], tokens[:, 0])
    with pytest.raises(ValueError, match="at least two"):
        conv_trunk((8,))
    with pytest.raises(ValueError, match="out_dim=5"):
        ConvNetEncoder(["fixed"], channels=(8, 8), out_dim=5)


def test_keypoint_tokens_are_each_keypoints_own_projection() -> None:
    images = {c: torch.randint(0, 255, (2, 3, 3, 32, 32), dtype=torch.uint8) for c in ("fixed", "in_hand")}
    torch.manual_seed(0)
    per_frame = ConvNetEncoder(["fixed", "in_hand"], channels=(8, 16), out_dim=12)
    torch.manual_seed(0)  # the same trunks and poolers: they are built before the keypoint projections
    per_keypoint = ConvNetEncoder(["fixed", "in_hand"], channels=(8, 16), out_dim=12, keypoint_tokens=True)
    keypoints, tokens = per_frame(images), per_keypoint(images)
    assert tokens.shape == (2, 2, 3, 6, 12)  # (b, n, t, k, d)
    for index, camera in enumerate(per_keypoint.cameras):
        projection = per_keypoint.keypoint_tokens[camera]
        for k in range(6):
            xy = keypoints[:, index, :, 0, 2 * k : 2 * k + 2]  # (b, t, 2)
            expected = xy @ projection.weight[k] + projection.bias[k]
            torch.testing.assert_close(tokens[:, index, :, k], expected)
    tokens.square().sum().backward()
    assert all(p.grad is not None for p in per_keypoint.parameters())
