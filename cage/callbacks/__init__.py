"""Training callbacks: EMA with Diffusion Policy's warm-up, throughput, config tracking, policy export, and
closed-loop success in the simulator as a metric to select checkpoints by."""

from cage.callbacks.closed_loop import ClosedLoopSuccess
from cage.callbacks.ema import DiffusionEMA
from cage.callbacks.run import ExportPolicy, SamplesPerSecond, TrackedConfig, run_directory, selection_metric

__all__ = [
    "ClosedLoopSuccess",
    "DiffusionEMA",
    "ExportPolicy",
    "SamplesPerSecond",
    "TrackedConfig",
    "run_directory",
    "selection_metric",
]
