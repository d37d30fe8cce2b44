"""Jobs for the worker-pool tests, in a module of their own: a spawned worker imports the module of the
function it runs, and this one imports nothing heavy (a test module pulls in torch, seconds per worker)."""

from __future__ import annotations

import os
import time


def exit_in_job_one(job: int) -> int:
    """Job 1 dies after a moment as the out-of-memory killer ends a worker (no exception, no cleanup)."""
    if job == 1:
        time.sleep(1.0)
        os._exit(137)
    return 10 * job


def later_jobs_finish_first(job: int) -> int:
    time.sleep(0.2 * (3 - job))
    return 10 * job
