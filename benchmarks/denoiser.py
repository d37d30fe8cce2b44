"""One denoiser call at batch 1, as a prediction's DDIM loop makes it at each step: cage's convolutions
(`cage.nn.Conv1d`: on a CPU, the few-row ones as one matrix product) against nn.Conv1d's own path.

CAGE's Attn-UNet and DP's FiLM UNet at the paper configurations (CAGE with a one-layer DINOv2: the denoiser
does not depend on it), random weights; the condition is what the policy's observation encoding gives,
fixed once as `sample_actions` fixes it. Each round times both paths in turn (a prediction's worth of
calls each), so that a load change on a shared machine affects both alike; the table gives medians and
the ratios, also of the calls' CPU time. fp32, and bf16 with the policy's bf16 weight copies
(`set_inference_precision("bf16-mixed")`) where the CPU computes in bf16. OpenMP's threads wait as
`cage evaluate`'s do (the runtime's default; latency.py has them wait passively, which on a quiet machine
makes these calls ~35 % slower: measured 52 -> 72 ms for the Attn-UNet in fp32).

    python benchmarks/denoiser.py [--repeats 10] [--threads N] [--out benchmarks/results]
    python benchmarks/denoiser.py --smoke     # tiny UNets, seconds (CI: the script keeps working)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from contextlib import nullcontext
from datetime import datetime, timezone
from pathlib import Path

import torch

from cage import constants as K
from cage.nn.conv import stock_convolutions
from cage.policies import CAGE, DP, DiffusionPolicy

from machine import RunConditions, cpu_has_native_bf16, cpu_name, describe

PATHS = ("nn.Conv1d", "cage")


def build_policies(smoke: bool) -> dict[str, DiffusionPolicy]:
    one_layer = {"num_hidden_layers": 1}
    if smoke:
        tiny = dict(image_size=28, resize_size=32, unet_down_dims=(16, 32), num_inference_steps=2)
        one_layer.update(hidden_size=32, num_attention_heads=2)
        policies = {
            "CAGE": CAGE(backbone="vits14", token_dim=32, perceiver_layers=1, perceiver_heads=2, unet_heads=2,
                         backbone_overrides=one_layer, unet_step_embed_dim=32, **tiny),
            "DP": DP(encoder="cnn", cnn_channels=(8, 8), feature_dim=16, **tiny),
        }  # fmt: skip
    else:
        policies = {"CAGE": CAGE(backbone="vitl14", backbone_overrides=one_layer), "DP": DP()}
    for policy in policies.values():
        policy.eval()
    return policies


def denoiser_call(policy: DiffusionPolicy) -> Callable[[], torch.Tensor]:
    """One denoising step's `predict_noise` on a batch of one, its condition computed once beforehand."""
    size, t_o = policy.image_size, policy.obs_horizon
    generator = torch.Generator().manual_seed(0)
    batch = {
        K.IMAGES: {c: torch.randint(0, 256, (1, t_o, 3, size, size), dtype=torch.uint8, generator=generator)
                   for c in policy.cameras},
        K.PROPRIO: torch.randn(1, t_o, K.ACTION_DIM, generator=generator),
    }  # fmt: skip
    noisy = torch.randn(1, policy.action_horizon, K.ACTION_DIM, generator=generator)
    timesteps = torch.full((1,), 500, dtype=torch.long)
    with torch.no_grad(), policy.precision_region():
        cond = policy.fix_condition(policy.encode_observations(batch))

    def call() -> torch.Tensor:
        with torch.no_grad(), policy.precision_region():
            return policy.predict_noise(noisy, timesteps, cond, batch)

    return call


def measure(policies: dict[str, DiffusionPolicy], precisions: list[str], repeats: int) -> dict:
    """Row ("CAGE, fp32", ...) -> path -> per round: ms and CPU ms per call (the mean of a prediction's)."""
    times: dict[str, dict[str, list[dict[str, float]]]] = {}
    for precision in precisions:
        for name, policy in policies.items():
            policy.set_inference_precision("bf16-mixed" if precision == "bf16" else "32-true")
            call, calls = denoiser_call(policy), policy.num_inference_steps
            row = times[f"{name}, {precision}"] = {path: [] for path in PATHS}
            for round_ in range(1 + repeats):  # the first round warms up
                for path in PATHS:
                    with stock_convolutions(policy) if path == "nn.Conv1d" else nullcontext():
                        start, cpu_start = time.perf_counter(), time.process_time()
                        for _ in range(calls):
                            call()
                        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
                    if round_:
                        row[path].append({"ms": wall / calls * 1e3, "cpu_ms": cpu / calls * 1e3})
            spent = ", ".join(f"{p} {statistics.median(r['ms'] for r in row[p]):.1f} ms" for p in PATHS)
            print(f"  {name}, {precision}: {spent}", flush=True)
            policy.set_inference_precision("32-true")
    return times


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=10, help="timed rounds (after one warm-up round)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--precision", nargs="+", choices=("fp32", "bf16"), default=None,
                        help="default: fp32, and bf16 on a CPU that computes in bf16")  # fmt: skip
    parser.add_argument("--smoke", action="store_true", help="tiny UNets, to check the script runs")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    precisions = args.precision or (["fp32", "bf16"] if cpu_has_native_bf16() else ["fp32"])
    policies = build_policies(args.smoke)
    conditions = RunConditions()
    times = measure(policies, precisions, args.repeats)
    medians = {
        row: {path: {unit: statistics.median(r[unit] for r in rounds) for unit in ("ms", "cpu_ms")}
              for path, rounds in paths.items()}
        for row, paths in times.items()
    }  # fmt: skip
    meta = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "device": cpu_name(),
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
        "smoke": args.smoke,
        "machine": conditions.record(),
        "calls_per_round": {name: p.num_inference_steps for name, p in policies.items()},
    }
    lines = [
        f"Denoiser call at batch 1, {meta['device']}, {meta['threads']} threads (OpenMP wait policy "
        f"{meta['omp_wait_policy']}); {describe(meta['machine'])}; medians of {args.repeats} rounds.",
        "",
        "| denoiser, precision | nn.Conv1d ms | cage ms | cage / nn.Conv1d | by CPU time |",
        "|---|---:|---:|---:|---:|",
    ]
    for row, m in medians.items():
        stock, ours = m["nn.Conv1d"], m["cage"]
        lines.append(
            f"| {row} | {stock['ms']:.1f} | {ours['ms']:.1f} | {ours['ms'] / stock['ms']:.2f} | "
            f"{ours['cpu_ms'] / stock['cpu_ms']:.2f} |"
        )
    table = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    name = "denoiser_smoke" if args.smoke else "denoiser"
    (args.out / f"{name}.md").write_text(table)
    record = {**meta, "medians": medians, "rounds": times}
    (args.out / f"{name}.json").write_text(json.dumps(record, indent=2))
    print()
    print(table)


if __name__ == "__main__":
    main(sys.argv[1:])
