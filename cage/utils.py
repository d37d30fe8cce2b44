"""Small helpers shared across the package."""

from __future__ import annotations

import contextlib
import functools
import importlib.metadata
import io
import json
import os
import platform
import re
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from tqdm.auto import tqdm

_Fn = TypeVar("_Fn", bound=Callable[..., Any])

# Distributions whose version shapes a run's figures: the kernels, the simulator's physics and rendering,
# the JPEG codec of the shards.
RECORDED_DISTRIBUTIONS = ("cage", "torch", "lightning", "numpy", "mujoco", "pillow", "simplejpeg")


def float32_math(fn: _Fn) -> _Fn:
    """Run ``fn`` (geometry: poses, points) in float32 inside an autocast region too, where a matrix
    product runs in bf16 and rounds metres to a few millimetres (0.8123 m -> 0.8125 m): the validation
    errors of a bf16-mixed fit, a spatially augmented RISE-lite chunk. The device is the first tensor
    argument's (positional, then keyword)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        import torch  # here: cage.utils stays importable without loading torch

        tensor = next((a for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)), None)
        device = tensor.device.type if tensor is not None else "cpu"
        if device not in ("cpu", "cuda") or not torch.is_autocast_enabled(device):
            return fn(*args, **kwargs)
        with torch.autocast(device, enabled=False):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary sibling, then rename it over ``path`` (never a half-written file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def refuse_to_replace(path: Path, overwrite: bool, what: str) -> None:
    """Raise, before any work, when ``path`` (a report's last file) exists and ``overwrite`` is not set."""
    if path.exists() and not overwrite:
        raise FileExistsError(
            f"{path.parent} already holds {what} ({path.name}); pass --overwrite true to replace it, or "
            "another --out"
        )


def read_json_object(path: Path, error: type[Exception] = ValueError) -> dict[str, Any]:
    """A JSON object from ``path``; ``error`` names the file when it is missing, not JSON or not an object."""
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise error(f"{path}: missing") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{path}: not JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise error(f"{path}: expected a JSON object")
    return value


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


def software_versions() -> dict[str, str]:
    """Python's version and those of `RECORDED_DISTRIBUTIONS` that are installed, e.g. for a results file:
    the same weights and seeds give other figures on another MuJoCo, torch or CPU."""
    versions = {"python": platform.python_version()}
    for name in RECORDED_DISTRIBUTIONS:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            versions[name] = importlib.metadata.version(name)
    return versions
