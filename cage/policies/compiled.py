"""A policy's denoiser compiled into one graph, eager again after a failure."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch


class CompiledDenoiser:
    """``predict_noise`` through `torch.compile` (one graph, static shapes), for the DDIM loop.

    Compiling happens at the first call (and again for new shapes or dtypes). If compiling or a compiled
    call fails (no C++ compiler, an op the compiler does not take), that is warned about once and every
    later call runs ``predict_noise`` eagerly: the eager call raises again whatever is not about compiling.

    Args:
        predict_noise: the policy's ``predict_noise``.
        owner: the policy's name, for the warning.
        mode: `torch.compile`'s mode ("reduce-overhead": CUDA graphs).
        backend: `torch.compile`'s backend.
    """

    def __init__(
        self,
        predict_noise: Callable[..., torch.Tensor],
        owner: str,
        mode: str | None,
        backend: str | Callable,
    ) -> None:
        self.predict_noise, self.owner = predict_noise, owner
        self.compiled: Callable[..., torch.Tensor] | None = torch.compile(
            predict_noise, mode=mode, backend=backend, fullgraph=True, dynamic=False
        )

    def __call__(self, *args: Any) -> torch.Tensor:
        if self.compiled is None:
            return self.predict_noise(*args)
        # A CUDA graph reuses its output memory: the last step's noise, already used, may be overwritten.
        torch.compiler.cudagraph_mark_step_begin()
        try:
            return self.compiled(*args)
        except Exception as exc:
            cause = getattr(exc, "inner_exception", None) or exc  # what a compiler backend raised
            reason = (str(cause).strip().splitlines() or [""])[0]  # compilers' messages run to pages
            warnings.warn(
                f"{self.owner}: the compiled denoiser failed ({type(cause).__name__}: {reason}); it runs "
                "eagerly from now on",
                stacklevel=4,
            )
            self.compiled = None
            return self.predict_noise(*args)
