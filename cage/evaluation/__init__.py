"""Closed-loop evaluation: rollouts in the simulator across generalization levels, and their report.

- `evaluate`: a policy folder x a task x every level of a levels file -> ``results.json`` (stage-wise
  success per level), CSV, plots, videos, the evaluation positions, every trial's poses and commands
  (`read_trajectories`) and how its grasp went (`cage.evaluation.grasps`); `evaluate_policy`, the same
  for a policy in memory (`cage.callbacks.ClosedLoopSuccess` evaluates the one being trained).
- `TemporalEnsemble`: the ACT-style ensemble of overlapping action chunks (shared with the real-robot
  runtime).
- `generate_positions`: seeded, stratified initial object poses, the same for every policy.
- `rollout` / `rollout_batch`: episodes of the closed loop (several in lockstep, batched inference).
- `ObservationHistory`, `PostProcess`: the other loop pieces the real-robot runtime reuses.
- `cage.evaluation.reliance` (offline, not imported here): which inputs a policy's denoising loss depends
  on, each swapped with another episode's (`cage reliance`).
"""

from cage.evaluation.artifacts import format_table, read_trajectories
from cage.evaluation.closed_loop import evaluate, evaluate_policy, run_evaluation
from cage.evaluation.control import ObservationHistory, PostProcess
from cage.evaluation.ensemble import TemporalEnsemble
from cage.evaluation.positions import generate_positions, load_positions, positions_document
from cage.evaluation.records import Trajectory, TrialRecord
from cage.evaluation.rollout import RolloutConfig, rollout, rollout_batch

__all__ = [
    "ObservationHistory",
    "PostProcess",
    "RolloutConfig",
    "TemporalEnsemble",
    "Trajectory",
    "TrialRecord",
    "evaluate",
    "evaluate_policy",
    "format_table",
    "generate_positions",
    "load_positions",
    "positions_document",
    "read_trajectories",
    "rollout",
    "rollout_batch",
    "run_evaluation",
]
