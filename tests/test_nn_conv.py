"""`cage.nn.Conv1d`: nn.Conv1d's results and gradients whichever path it takes, and the path it takes."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cage.nn import conv as conv_module
from cage.nn.conv import MAX_MATMUL_ROWS, Conv1d, stock_convolutions
from cage.nn.unet1d import AttnUnet1D, ConditionalUnet1D


def record_stock_calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, ...]]:
    """The input shapes nn.Conv1d's own path (ATen's convolution) is called with, from now on."""
    calls: list[tuple[int, ...]] = []
    stock = nn.Conv1d._conv_forward

    def recorded(self: nn.Conv1d, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None):
        calls.append(tuple(x.shape))
        return stock(self, x, weight, bias)

    monkeypatch.setattr(nn.Conv1d, "_conv_forward", recorded)
    return calls


@pytest.fixture
def stock_path_calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, ...]]:
    """`record_stock_calls`, with the matmul path open to these tests' small weights too."""
    monkeypatch.setattr(conv_module, "MIN_MATMUL_WEIGHTS", 0)
    return record_stock_calls(monkeypatch)


@pytest.mark.parametrize(
    "batch, channels_in, channels_out, length, kernel, stride, padding, bias",
    [
        (1, 32, 48, 6, 5, 1, 2, True),  # a UNet block's conv at the deepest level
        (2, 16, 16, 7, 3, 1, 1, False),
        (1, 24, 24, 12, 3, 2, 1, True),  # the downsampling conv, odd or even lengths
        (1, 24, 24, 11, 3, 2, 1, True),
        (3, 8, 10, 4, 1, 1, 0, True),  # the 1x1 residual
        (1, 8, 10, 9, 4, 1, 0, True),  # even kernel, no padding
    ],
)
def test_the_matmul_path_gives_nn_conv1d_outputs_and_gradients(
    batch, channels_in, channels_out, length, kernel, stride, padding, bias, stock_path_calls
):
    torch.manual_seed(0)
    conv = Conv1d(channels_in, channels_out, kernel, stride=stride, padding=padding, bias=bias)
    x = torch.randn(batch, channels_in, length, requires_grad=True)
    out = conv(x)
    assert stock_path_calls == []  # few rows: the matmul path
    expected = F.conv1d(x, conv.weight, conv.bias, stride=stride, padding=padding)
    assert out.shape == expected.shape
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)

    grad = torch.randn_like(out)
    ours = torch.autograd.grad(out, [x, conv.weight], grad)
    reference = torch.autograd.grad(expected, [x, conv.weight], grad)
    for a, b in zip(ours, reference, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_many_rows_take_nn_conv1d_own_path_with_its_outputs(stock_path_calls):
    conv = Conv1d(8, 8, 3, padding=1)
    few, many = torch.randn(1, 8, MAX_MATMUL_ROWS), torch.randn(2, 8, MAX_MATMUL_ROWS)
    conv(few)
    assert stock_path_calls == []
    out = conv(many)
    assert stock_path_calls == [(2, 8, MAX_MATMUL_ROWS)]
    torch.testing.assert_close(out, F.conv1d(many, conv.weight, conv.bias, padding=1))
    conv(torch.randn(8, 4))  # unbatched input: nn.Conv1d's own handling
    assert len(stock_path_calls) == 2


def test_small_weights_take_nn_conv1d_own_path(stock_path_calls, monkeypatch):
    monkeypatch.setattr(conv_module, "MIN_MATMUL_WEIGHTS", 8 * 8 * 3 + 1)
    Conv1d(8, 8, 3, padding=1)(torch.randn(1, 8, 4))
    assert stock_path_calls == [(1, 8, 4)]
    Conv1d(8, 9, 3, padding=1)(torch.randn(1, 8, 4))
    assert len(stock_path_calls) == 1


def test_under_bf16_autocast_it_computes_in_bf16_as_nn_conv1d_does(stock_path_calls):
    torch.manual_seed(0)
    conv, x = Conv1d(32, 32, 5, padding=2), torch.randn(1, 32, 6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(x)
        assert stock_path_calls == []
        expected = nn.Conv1d.forward(conv, x)
    assert out.dtype == expected.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), expected.float(), rtol=0.02, atol=0.02)


def test_it_is_an_nn_conv1d_with_its_state_dict_and_rejects_what_it_cannot_compute():
    conv = Conv1d(4, 6, 3, padding=1)
    stock = nn.Conv1d(4, 6, 3, padding=1)
    assert isinstance(conv, nn.Conv1d)  # weight decay, bf16 copies and initialization see it
    stock.load_state_dict(conv.state_dict())
    x = torch.randn(1, 4, 5)
    torch.testing.assert_close(conv(x), stock(x))
    for bad in (dict(groups=2), dict(dilation=2), dict(padding_mode="reflect"), dict(padding="same")):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Conv1d(4, 6, 3, **bad)


@pytest.mark.parametrize("unet", ["attn", "film"])
def test_the_unets_give_the_same_noise_as_with_nn_conv1d_throughout(unet: str, stock_path_calls):
    torch.manual_seed(0)
    if unet == "attn":
        net = AttnUnet1D(cond_dim=16, down_dims=(16, 32, 64), num_heads=2, step_embed_dim=16)
        cond = torch.randn(1, 4, 16)
    else:
        net = ConditionalUnet1D(global_cond_dim=12, down_dims=(16, 32, 64), step_embed_dim=16)
        cond = torch.randn(1, 12)
    sample = torch.randn(1, 20, 10)
    convolutions = [m for m in net.modules() if isinstance(m, nn.Conv1d)]
    with torch.no_grad():
        ours = net(sample, 7, cond)
        many_rows = len(stock_path_calls)  # the full-length level's convolutions (20 positions)
        assert 0 < many_rows < len(convolutions)
        assert all(shape[-1] > MAX_MATMUL_ROWS for shape in stock_path_calls)
        with stock_convolutions(net):
            stock = net(sample, 7, cond)
        assert len(stock_path_calls) == many_rows + len(convolutions)  # inside: all on nn.Conv1d's path
        after = net(sample, 7, cond)
    assert len(stock_path_calls) == 2 * many_rows + len(convolutions)  # after: as before
    torch.testing.assert_close(ours, stock, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(after, ours, rtol=0, atol=0)


def test_at_the_paper_configuration_the_wide_levels_take_the_matmul_path(monkeypatch):
    calls = record_stock_calls(monkeypatch)
    net = AttnUnet1D().eval()  # 256-512-1024; CAGE's T_o + T_a = 24 positions: levels of 24, 12, 6
    convolutions = [m for m in net.modules() if isinstance(m, nn.Conv1d)]
    with torch.no_grad():
        net(torch.randn(1, 24, 10), 3, torch.randn(1, 4, 512))
    assert 0 < len(calls) < len(convolutions) / 2
    assert not [shape for shape in calls if shape[-1] == 6]  # the 1024-channel level: all matmul
