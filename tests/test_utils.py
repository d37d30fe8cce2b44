"""Shared helpers: progress bars that keep log files short."""

from __future__ import annotations

import io
import sys

from cage.utils import progress_bar


def test_progress_bar_in_a_log_file_redraws_every_30_s_and_ends_complete(monkeypatch) -> None:
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)
    out = io.StringIO()
    with progress_bar(total=200, file=out, desc="steps") as bar:
        assert bar.mininterval == 30.0  # tqdm's 0.1 s would write a line per update into a log file
        for _ in range(200):
            bar.update(1)
    assert "200/200" in out.getvalue().split("\r")[-1]


def test_progress_bar_in_a_terminal_refreshes_often(monkeypatch) -> None:
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert progress_bar(total=1, file=io.StringIO()).mininterval == 0.1
    assert progress_bar(total=1, file=io.StringIO(), mininterval=5).mininterval == 5
