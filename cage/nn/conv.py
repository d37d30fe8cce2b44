"""`Conv1d`: `nn.Conv1d` whose few-row CPU products run as one well-shaped matrix product.

At batch 1 ATen's CPU convolution takes its im2col path (`_slow_conv2d_forward`): it multiplies the
weight by a (C_in * k, L) column matrix laid out along L, a layout in which its GEMM streams the weight
slowly when L is small. The 1-D UNets' denoising steps at inference are such products, with few
positions (6 at the paper's deepest level) and most of the parameters. `F.linear` over the unfolded
input, (L, C_in * k) rows against the same weight, is the same product in the layout GEMM is fast in:
measured on 2 Zen 4 cores, 1024 -> 1024 channels, k = 5, L = 6 in float32, 4.0-7.2 ms by `F.conv1d`,
1.9-2.6 ms so; a whole denoiser call 0.74-0.94x in fp32 over three runs of `benchmarks/denoiser.py`.
With many rows (training batches, long sequences) `nn.Conv1d`'s own path is mostly as fast or faster,
and on a GPU it is cuDNN's: both are kept there. The parameters are `nn.Conv1d`'s: same state dict, same
initialization, the same results to float rounding.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

# Where the matrix product wins on CPU (measured on the UNets' shapes at batch 1, 2, 4 and 16): at most this
# many output positions in all (batch x length), and a weight of at least this many elements (below it, the
# unfolding's overhead is more than the gain: ~20 us a call).
MAX_MATMUL_ROWS = 16
MIN_MATMUL_WEIGHTS = 2**17


class Conv1d(nn.Conv1d):
    """`nn.Conv1d` (zero padding, no dilation, no groups) that multiplies unfolded columns on CPU when
    batch x output length <= `MAX_MATMUL_ROWS` and the weight has >= `MIN_MATMUL_WEIGHTS` elements."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if self.groups != 1 or self.dilation != (1,) or self.padding_mode != "zeros":
            raise ValueError(
                f"cage.nn.Conv1d supports groups=1, dilation=1 and zero padding only, got "
                f"groups={self.groups}, dilation={self.dilation[0]}, padding_mode={self.padding_mode!r}"
            )
        if isinstance(self.padding, str):
            raise ValueError(f"cage.nn.Conv1d takes an integer padding, got {self.padding!r}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, L) -> (B, C_out, L_out)."""
        (kernel,), (stride,), (padding,) = self.kernel_size, self.stride, self.padding
        length_out = (x.shape[-1] + 2 * padding - kernel) // stride + 1
        if (
            x.device.type != "cpu"
            or x.dim() != 3
            or x.shape[0] * length_out > MAX_MATMUL_ROWS
            or self.weight.numel() < MIN_MATMUL_WEIGHTS
        ):
            return super().forward(x)
        columns = F.pad(x, (padding, padding)).unfold(2, kernel, stride)  # (b, c_in, l_out, k)
        columns = rearrange(columns, "b c l k -> b l (c k)")
        # Under autocast F.linear casts as F.conv1d would (both run in the autocast dtype).
        out = F.linear(columns, self.weight.flatten(1), self.bias)  # (b, l_out, c_out)
        return rearrange(out, "b l c -> b c l")


@contextmanager
def stock_convolutions(module: nn.Module) -> Iterator[None]:
    """Inside: every `Conv1d` of ``module`` on nn.Conv1d's own path, as plain PyTorch code (the official
    code's) runs it; the baseline the benchmarks measure against."""
    convolutions = [m for m in module.modules() if isinstance(m, Conv1d)]
    for conv in convolutions:
        conv.forward = nn.Conv1d.forward.__get__(conv)
    try:
        yield
    finally:
        for conv in convolutions:
            del conv.forward
