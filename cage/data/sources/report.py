"""What every converter does at its end: write the shards from its episode stream, and leave a report beside
the manifest of what it kept, what it dropped and why."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterable, Sized
from pathlib import Path
from typing import Any

REPORT_NAME = "conversion.json"
MAX_PRINTED_DROPS = 20


def write_report(manifest: Path, report: dict[str, Any], what: str, total: int) -> Path:
    """Write ``report`` as ``conversion.json`` beside ``manifest`` and print its drops to stderr.

    Args:
        manifest: the shard set's manifest.json.
        report: the converter's report; its ``dropped`` entries hold ``what`` and ``reason``.
        what: the key naming a dropped episode in its source (``episode_index``, ``folder``).
        total: how many episodes the conversion tried.

    Returns:
        The report's path.
    """
    path, staged = manifest.parent / REPORT_NAME, manifest.parent / f".{REPORT_NAME}.tmp"
    staged.write_text(json.dumps(report, indent=2))
    os.replace(staged, path)  # a reader never sees half a report
    dropped = report.get("dropped") or []
    if dropped:
        print(f"dropped {len(dropped)} of {total} episodes (see {path}):", file=sys.stderr)
        for entry in dropped[:MAX_PRINTED_DROPS]:
            print(f"  {what.replace('_', ' ')} {entry[what]}: {entry['reason']}", file=sys.stderr)
    return path


def write_converted(
    episodes: Iterable[Any],
    out: str | Path,
    fps: float,
    episodes_per_shard: int,
    overwrite: bool,
    kept: Sized,
    dropped: list[dict[str, Any]],
    what: str,
    where: Path,
) -> Path:
    """`write_shards` over a converter's stream; if it dropped every episode, one error with the first reason.

    Args:
        episodes: the stream, filling ``kept`` and ``dropped`` as it is consumed.
        what: the key naming a dropped episode in its source; where: the source, for the message.
    """
    from cage.data.shards import write_shards

    try:
        return write_shards(episodes, Path(out), episodes_per_shard, fps, progress=False, overwrite=overwrite)
    except ValueError as exc:
        if len(kept) or not dropped:
            raise
        first = dropped[0]
        raise ValueError(
            f"{where}: none of the {len(dropped)} episodes could be converted; "
            f"{what.replace('_', ' ')} {first[what]}: {first['reason']}"
        ) from exc
