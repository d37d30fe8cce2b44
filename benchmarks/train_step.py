"""Training step time and memory of CAGE: samples/s and peak memory per batch size and precision.

One step is what `cage fit` does per batch: the loss (encoders, perceiver, Attn-UNet), backward, AdamW and
the EMA update (`DiffusionEMA`: only what trains is averaged). The batch is synthetic (uint8 frames at
the policy's crop, normalized actions), the weights random: time and memory do not depend on them.

- ``--policy full``: the paper's configuration (DINOv2-L frozen + LoRA, T_o 4, two cameras, 224 crops);
- ``--policy demo``: make demo's CPU preset (experiments/presets/cpu.yaml + cpu_cnn.yaml).

On a GPU the peak is torch's allocator peak; on CPU the process's peak resident memory (which only grows:
run batch sizes in increasing order, and the differences estimate the activations per sample), beside the
bytes of what a step holds besides activations (weights, the EMA, AdamW's moments).

    python benchmarks/train_step.py --policy full --batch 2 --steps 3          # CPU
    python benchmarks/train_step.py --policy full --batch 16 64 --device cuda --precision bf16
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch
import yaml

from cage import constants as K
from cage.callbacks import DiffusionEMA
from cage.policies import CAGE

from machine import RunConditions, cpu_name, describe

ROOT = Path(__file__).resolve().parents[1]
DEMO_PRESET = (
    "experiments/transport.yaml",
    "experiments/presets/cpu.yaml",
    "experiments/presets/cpu_cnn.yaml",
)


def build(policy: str, gradient_checkpointing: bool) -> CAGE:
    if policy == "full":
        return CAGE(backbone="vitl14", gradient_checkpointing=gradient_checkpointing)  # DINOv2-L, random
    init_args: dict = {}
    for config in DEMO_PRESET:  # the presets' model arguments, later files first
        init_args.update(yaml.safe_load((ROOT / config).read_text())["model"].get("init_args", {}))
    init_args["backbone"] = "vits14"  # unused by the CNN encoder; no download
    return CAGE(**init_args)


def synthetic_batch(policy: CAGE, batch: int, device: torch.device) -> dict:
    generator = torch.Generator().manual_seed(0)
    s, t_o = policy.image_size, policy.obs_horizon
    return {
        K.IMAGES: {
            c: torch.randint(0, 256, (batch, t_o, 3, s, s), dtype=torch.uint8, generator=generator).to(device)
            for c in policy.cameras
        },
        K.PROPRIO: (torch.rand(batch, t_o, 10, generator=generator) * 2 - 1).to(device),
        K.ACTION: (torch.rand(batch, policy.action_horizon, 10, generator=generator) * 2 - 1).to(device),
    }


def tensor_bytes(tensors) -> int:
    seen, total = set(), 0
    for t in tensors:
        if t.data_ptr() not in seen:
            seen.add(t.data_ptr())
            total += t.numel() * t.element_size()
    return total


def measure(policy: CAGE, batch: int, steps: int, precision: str, device: torch.device) -> dict:
    policy.train()
    ema = DiffusionEMA()
    ema.setup(None, policy, "fit")
    trainable = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=1e-4, fused=device.type in ("cpu", "cuda"))
    data = synthetic_batch(policy, batch, device)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16" else nullcontext()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    seconds = []
    for step in range(steps + 1):  # step 0 warms up
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        with autocast:
            loss = policy.compute_loss(data)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        ema._average_model.update_parameters(policy)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if step:
            seconds.append(time.perf_counter() - start)
        print(f"  batch {batch} {precision} step {step}: {seconds[-1] if step else 0:.3f} s", flush=True)
    average = list(ema.averaged_module.parameters())
    own = [a for a, p in zip(average, policy.parameters(), strict=True) if a.data_ptr() != p.data_ptr()]
    record = {
        "batch": batch,
        "precision": precision,
        "step_s": statistics.median(seconds),
        "samples_per_s": batch / statistics.median(seconds),
        "weights_gb": tensor_bytes(policy.parameters()) / 1e9,
        "trainable_gb": tensor_bytes(trainable) / 1e9,
        "ema_own_gb": tensor_bytes(own) / 1e9,  # what the average holds besides the shared frozen base
        "adam_state_gb": tensor_bytes(t for s in optimizer.state.values() for t in s.values() if t.dim())
        / 1e9,
    }
    if device.type == "cuda":
        record["peak_allocated_gb"] = torch.cuda.max_memory_allocated(device) / 1e9
    else:  # the process's peak resident memory so far (Linux: KiB); it only grows, batch after batch
        record["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9
    del ema, optimizer
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", choices=("full", "demo"), default="full")
    parser.add_argument("--batch", type=int, nargs="+", default=[2])
    parser.add_argument("--steps", type=int, default=3, help="timed steps per batch size (after one warm-up)")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    parser.add_argument(
        "--gradient_checkpointing", action="store_true", help="DINOv2 activation checkpointing"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    policy = build(args.policy, args.gradient_checkpointing).to(device)
    conditions = RunConditions()
    records = []
    for batch in args.batch:
        try:
            records.append(measure(policy, batch, args.steps, args.precision, device))
        except torch.OutOfMemoryError:  # reported, and the next size still runs
            records.append({"batch": batch, "precision": args.precision, "out_of_memory": True})
            policy.zero_grad(set_to_none=True)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    meta = {
        "policy": args.policy,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name(),
        "threads": torch.get_num_threads(),
        "machine": conditions.record(),
        "gradient_checkpointing": args.gradient_checkpointing,
        "parameters_m": sum(p.numel() for p in policy.parameters()) / 1e6,
        "trainable_m": sum(p.numel() for p in policy.parameters() if p.requires_grad) / 1e6,
    }
    lines = [f"Training step, {args.policy} CAGE ({meta['trainable_m']:.1f} M trainable of "
             f"{meta['parameters_m']:.1f} M), {meta['device']}, {meta['threads']} threads, "
             f"gradient checkpointing {'on' if args.gradient_checkpointing else 'off'}; "
             f"{describe(meta['machine'])}.", "",
             "| batch | precision | step s | samples/s | weights GB | EMA GB | AdamW GB | peak GB |",
             "|---:|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in records:
        if r.get("out_of_memory"):
            lines.append(f"| {r['batch']} | {r['precision']} | out of memory | | | | | |")
            continue
        peak = f"{r.get('peak_allocated_gb', r.get('peak_rss_gb', 0)):.2f}"
        lines.append(
            f"| {r['batch']} | {r['precision']} | {r['step_s']:.3f} | {r['samples_per_s']:.3g} | "
            f"{r['weights_gb']:.2f} | {r['ema_own_gb']:.2f} | {r['adam_state_gb']:.2f} | {peak} |"
        )
    table = "\n".join(lines) + "\n"
    suffix = "_ckpt" if args.gradient_checkpointing else ""
    name = f"train_step_{args.policy}_{device.type}_{args.precision}{suffix}"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{name}.md").write_text(table)
    (args.out / f"{name}.json").write_text(json.dumps({**meta, "records": records}, indent=2))
    print()
    print(table)


if __name__ == "__main__":
    main(sys.argv[1:])
