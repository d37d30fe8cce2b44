"""What a benchmark ran on: the CPU, whether it computes in bf16, and how much of it the run really had.

On a shared virtual machine the hypervisor can take a large share of the CPU time ("steal": 11-23 % over
whole latency runs on this project's 2-core machine, 50 % at moments by `top`), which slows the figures
and makes seconds from different runs incomparable; each benchmark records the share it ran under.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path

PROC_STAT, PROC_CPUINFO = Path("/proc/stat"), Path("/proc/cpuinfo")


def _cpuinfo(field: str) -> str:
    """The first core's ``field`` in /proc/cpuinfo ("" where there is none)."""
    for line in PROC_CPUINFO.read_text().splitlines() if PROC_CPUINFO.exists() else []:
        if line.startswith(field):
            return line.split(":", 1)[1].strip()
    return ""


def cpu_name() -> str:
    return _cpuinfo("model name") or platform.processor() or platform.machine()


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes in bf16 (AVX-512 BF16 or AMX), rather than emulating it."""
    return bool({"avx512_bf16", "amx_bf16"} & set(_cpuinfo("flags").split()))


@dataclass(frozen=True)
class CpuTimes:
    """The machine's CPU time so far, all cores, in clock ticks (the first line of /proc/stat)."""

    total: int
    steal: int

    @classmethod
    def now(cls) -> CpuTimes | None:
        """None where there is no /proc/stat (not Linux)."""
        if not PROC_STAT.exists():
            return None
        # cpu user nice system idle iowait irq softirq steal guest guest_nice; guest time is already
        # counted in user and nice.
        ticks = [int(v) for v in PROC_STAT.read_text().split("\n", 1)[0].split()[1:9]]
        return cls(total=sum(ticks), steal=ticks[7])


class RunConditions:
    """The CPU's state over a benchmark run: start it before the timed work, `record()` after it."""

    def __init__(self) -> None:
        self.load_before, self.times_before = os.getloadavg()[0], CpuTimes.now()

    def record(self) -> dict:
        """``cpu``, ``cores``, the 1-minute load average before and after, and ``steal``: the share of
        the machine's CPU time the hypervisor gave to other guests while the run went (None: unknown)."""
        times_after, steal = CpuTimes.now(), None
        if self.times_before is not None and times_after is not None:
            elapsed = times_after.total - self.times_before.total
            steal = (times_after.steal - self.times_before.steal) / elapsed if elapsed > 0 else 0.0
        return {
            "cpu": cpu_name(),
            "cores": os.cpu_count(),
            "load_average_1min": {"before": self.load_before, "after": os.getloadavg()[0]},
            "cpu_steal": steal,
        }


def describe(conditions: dict) -> str:
    """The load part of a table's caption, from `RunConditions.record`."""
    load, steal = conditions["load_average_1min"], conditions["cpu_steal"]
    line = f"{conditions['cores']} cores, load average {load['before']:.1f} -> {load['after']:.1f}"
    return line if steal is None else f"{line}, {steal:.0%} of the CPU time taken by the host (steal)"
