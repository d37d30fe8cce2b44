"""The simulator's numbers: expert success per task and level, render and physics speed, demo generation.

1. Expert success: each task's scripted expert from seeds 0..N-1 (the seeds `cage data generate` tries
   first) at every level of the built-in levels file (physics does not depend on the image size).
2. Speed at 224 px: fixed-camera RGB, RGB + depth, a full observation (both cameras), physics ticks.
3. Generation: ``cage data generate --task transport --episodes 50`` through `generate`, timed.

    python benchmarks/sim.py [--seeds 20] [--demos 50] [--workers 2] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from cage.data.sources.sim import generate
from cage.sim import TASKS, TabletopEnv, load_levels
from cage.sim.experts import seeded_rollout
from cage.sim.physics import SUBSTEPS


def expert_success(seeds: int) -> dict[str, dict[str, dict]]:
    """Task -> level -> successes, failed seeds and (dumping) the mean number of balls poured."""
    table: dict[str, dict[str, dict]] = {}
    for task in TASKS:
        for name, level in load_levels().items():
            with TabletopEnv(task, level=level, image_size=64) as env:
                rollouts = [seeded_rollout(env, seed) for seed in range(seeds)]
            entry = {
                "successes": sum(r.success for r in rollouts),
                "episodes": seeds,
                "failed_seeds": [s for s, r in enumerate(rollouts) if not r.success],
                "mean_ticks": float(np.mean([len(r.actions) for r in rollouts])),
            }
            if task == "dumping":
                entry["mean_balls_in_bowl"] = float(np.mean([r.info["balls_in_bowl"] for r in rollouts]))
            table.setdefault(task, {})[name] = entry
            print(task, name, entry, flush=True)
    return table


def speed(repeats: int = 100) -> dict[str, dict[str, float]]:
    """Per task, calls per second at 224 px: renders, observations, physics ticks, env steps."""
    table = {}
    for task in TASKS:
        with TabletopEnv(task, level="L0", image_size=224) as env:
            env.reset()
            table[task] = _task_speed(env, repeats)
        print(task, {k: round(v) for k, v in table[task].items()}, flush=True)
    return table


def _task_speed(env: TabletopEnv, repeats: int) -> dict[str, float]:
    def rate(call, *args, **kwargs) -> float:
        start = time.perf_counter()
        for _ in range(repeats):
            call(*args, **kwargs)
        return repeats / (time.perf_counter() - start)

    physics, renderer, fixed = env.physics, env._renderer, env.physics.camera("fixed")
    position, rotation = physics.tcp_pose()
    ticks = rate(physics.step, position, rotation, 0.08)
    return {
        "fixed_rgb_fps": rate(renderer.render, physics.data, fixed),
        "fixed_rgbd_fps": rate(renderer.render, physics.data, fixed, depth=True),
        "observation_per_s": rate(env._observe),
        "physics_ticks_per_s": ticks,
        "physics_steps_per_s": ticks * SUBSTEPS,
        "env_steps_per_s": rate(env.step, np.concatenate([position, rotation[:2].ravel(), [0.08]])),
    }


def generation(demos: int, workers: int) -> dict[str, float]:
    """Seconds to write ``demos`` Transport demonstrations at 224 px with ``workers`` processes."""
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        generate("transport", demos, str(Path(folder) / "shards"), workers=workers, image_size=224)
        seconds = time.perf_counter() - start
    print(f"generate: {demos} transport demos, {workers} workers: {seconds:.1f} s", flush=True)
    return {"demos": demos, "workers": workers, "seconds": seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="expert episodes per task and level")
    parser.add_argument("--demos", type=int, default=50, help="Transport demonstrations to generate")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    record = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
        "load_average_at_start": os.getloadavg(),
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "speed_224px": speed(),
        "generation": generation(args.demos, args.workers),
        "expert_success": expert_success(args.seeds),
    }
    lines = ["| task | level | expert success | mean ticks |", "|---|---|---|---|"]
    for task, levels in record["expert_success"].items():
        for name, e in levels.items():
            lines.append(f"| {task} | {name} | {e['successes']}/{e['episodes']} | {e['mean_ticks']:.0f} |")
    for task, s in record["speed_224px"].items():
        lines.append(
            f"\n{task} at 224 px: fixed RGB {s['fixed_rgb_fps']:.0f} fps, "
            f"RGB + depth {s['fixed_rgbd_fps']:.0f} fps, both cameras {s['observation_per_s']:.0f}/s, "
            f"physics {s['physics_ticks_per_s']:.0f} ticks/s"
        )
    g = record["generation"]
    lines.append(f"\n{g['demos']} Transport demos at 224 px, {g['workers']} workers: {g['seconds']:.1f} s")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sim.md").write_text("\n".join(lines) + "\n")
    (args.out / "sim.json").write_text(json.dumps(record, indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
