"""Small helpers shared across the package."""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary sibling, then rename it over ``path`` (never a half-written file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def figure_png(figure: Any, dpi: int = 120) -> bytes:
    """A matplotlib figure (Agg canvas) as PNG bytes."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def progress_bar(*args: Any, **kwargs: Any) -> tqdm:
    """A tqdm bar that refreshes every 0.1 s in a terminal and every 30 s in a log file.

    tqdm's default redraws a line per update where stderr is not a terminal: thousands of lines in the
    log of a job that steps a bar per episode or control step.
    """
    kwargs.setdefault("mininterval", 0.1 if sys.stderr.isatty() else 30.0)
    return tqdm(*args, **kwargs)


def limit_threads(threads: int | None) -> None:
    """Use at most ``threads`` CPU threads for torch and for Mesa's software renderer (None: leave as is).

    Run beside a training on a small machine, an evaluation that takes every core for torch's
    intra-op pool and llvmpipe's rasterizer slows both jobs several times over (oversubscription).
    Call before the first render context is made: llvmpipe reads ``LP_NUM_THREADS`` then.
    """
    if threads is None:
        return
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    import torch

    torch.set_num_threads(threads)
    os.environ["LP_NUM_THREADS"] = str(threads)


def safe_file_name(name: str) -> str:
    """``name`` with every character outside ``[A-Za-z0-9_.-]`` replaced by ``_`` (levels, experiments)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


@contextlib.contextmanager
def atomic_directory(target: Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary sibling folder that replaces ``target`` only if the block succeeds.

    A failure leaves ``target`` as it was (nothing half-written, nothing already written lost).
    """
    target = Path(target)
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists; refusing to overwrite it")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        yield tmp
        if target.exists():
            backup = target.with_name(f".{target.name}.old")
            shutil.rmtree(backup, ignore_errors=True)
            os.replace(target, backup)
            os.replace(tmp, target)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.replace(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
