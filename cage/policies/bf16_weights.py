"""bf16 copies of the weights that bf16 autocast casts anew at every prediction.

Under bf16 autocast a Linear or convolution casts its float32 weight and bias to bf16 when it runs (once
per autocast region for weights that require grad, at every call for the others). For a batch-1
prediction that is a pass over every weight: CAGE's ~720 M parameters, ~4 GB of memory traffic per
prediction, about a tenth of its bf16 time on a 2-core CPU (`make bench`). `Bf16Weights.swapped_in` runs a
region with copies made once in their place: the same rounding, so the same results bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn

# The layers whose weights CPU and CUDA autocast run in bf16 (the ops linear, conv*, conv_transpose*).
AUTOCAST_BF16_LAYERS = (
    nn.Linear,
    nn.Conv1d,
    nn.Conv2d,
    nn.Conv3d,
    nn.ConvTranspose1d,
    nn.ConvTranspose2d,
    nn.ConvTranspose3d,
)


class Bf16Weights:
    """bf16 copies of ``module``'s Linear and convolution weights, swapped in for an autocast region.

    A copy is made at the first region and again when its parameter's version counter or storage has
    changed since: an in-place op on the parameter (`load_state_dict`, an unfused optimizer step) or a new
    parameter. Writes through ``p.data`` (Lightning's WeightAveraging swaps) and fused optimizer steps
    (AdamW ``fused=True``) change neither: `invalidate` after them (`DiffusionPolicy` does on its
    `load_state_dict` and `train()`). Outside a region the module holds its float32 weights, untouched. The
    copies cost half the float32 bytes of those weights.
    """

    def __init__(self, module: nn.Module):
        self.module = module
        self._copies: dict[int, tuple[nn.Parameter, tuple[int, int], torch.Tensor]] = {}

    def _weights(self) -> list[nn.Parameter]:
        return [
            p
            for m in self.module.modules()
            if isinstance(m, AUTOCAST_BF16_LAYERS)
            for p in (m.weight, m.bias)
            if p is not None and p.dtype == torch.float32
        ]

    @property
    def nbytes(self) -> int:
        """Bytes the copies hold."""
        return sum(copy.nbytes for *_, copy in self._copies.values())

    def invalidate(self) -> None:
        """Forget every copy: each is made again at the next region."""
        self._copies = {}

    @contextmanager
    def swapped_in(self) -> Iterator[None]:
        """Run the region with the bf16 copies in place of the float32 weights; only autocast can run
        these layers then (their inputs cast to bf16), as the caller's autocast region does."""
        weights, copies = self._weights(), {}
        for p in weights:
            stamp = (p._version, p.data_ptr())
            entry = self._copies.get(id(p))
            if entry is None or entry[0] is not p or entry[1] != stamp:
                entry = (p, stamp, p.detach().to(torch.bfloat16))
            copies[id(p)] = entry
        self._copies = copies  # copies of weights the module no longer has are dropped
        originals = [(p, p.data) for p in weights]
        try:
            for p in weights:
                p.data = copies[id(p)][2]
            yield
        finally:
            for p, data in originals:
                p.data = data
