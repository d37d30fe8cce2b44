"""Inference latency per control step of CAGE, DP and RISE-lite at full size, as ratios to DP.

One control step is one `predict_action` call on a batch of one: preprocessing, the encoders and the 16
DDIM denoising steps (the paper's appendix table: 280 / 100 / 130 ms on an RTX 3090 for CAGE / DP / RISE).
The policies are built at their paper configurations with random weights (the timing does not depend on
them); CAGE's LoRA is merged into per-camera copies of DINOv2-L, as `from_pretrained` does for inference.
Each repeat times every policy once, in turn, so that a load change on a shared machine affects all of
them alike; the table reports the median over repeats, in fp32 and under bf16 autocast.

    python benchmarks/latency.py [--repeats 3] [--threads N] [--device cpu] [--out benchmarks/results]
"""

from __future__ import annotations

import os

# On a CPU shared with other jobs, OpenMP threads that spin while a sibling is descheduled make every
# call 5-10x slower and erratic (measured here: DP 7-16 s instead of 1.3 s); waiting passively does not.
# It must be set before torch loads its OpenMP runtime.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from contextlib import nullcontext  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from cage import constants as K  # noqa: E402
from cage.data.actions import matrix_to_pose10  # noqa: E402
from cage.policies import CAGE, DP, DiffusionPolicy, RISELite  # noqa: E402

HEIGHT, WIDTH = 480, 640  # raw camera frames, as a RealSense D415 at 640 x 480
PAPER_MS = {"CAGE": 280, "DP": 100, "RISE-lite": 130}  # RTX 3090, 16 denoising steps each


def look_at(position: list[float], target: list[float]) -> list[list[float]]:
    """Camera-to-base pose of a camera at ``position`` looking at ``target``, image right = base +y."""
    position_, target_ = np.asarray(position), np.asarray(target)
    z = (target_ - position_) / np.linalg.norm(target_ - position_)
    x = np.array([0.0, 1.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.stack([x, np.cross(z, x), z], axis=1), position_
    return pose.tolist()


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def build_policies() -> dict[str, DiffusionPolicy]:
    """The three policies at their paper configurations, ready for inference."""
    policies = {
        # "vitl14": DINOv2-L's architecture with random weights (no download).
        "CAGE": CAGE(backbone="vitl14"),
        "DP": DP(),
        "RISE-lite": RISELite(),
    }
    for policy in policies.values():
        policy.eval()
        policy.prepare_for_inference()  # CAGE: merge each camera's LoRA, as from_pretrained does
    # RISE-lite maps its camera-frame actions to the base with the training data's calibration.
    calibration = look_at([0.2, 0.0, 0.9], [0.525, 0.0, 0.0])
    policies["RISE-lite"].data_manifest = {"cameras": {"fixed": {"camera_to_base": calibration}}}
    policies["RISE-lite"].action_codec.set_bounds([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0], 0.11)
    return policies


def observation(policy: DiffusionPolicy, generator: torch.Generator) -> dict:
    """A robot observation of batch 1 for ``policy``: raw frames, TCP poses and, for RGB-D, depth."""
    t_o = policy.obs_horizon
    frames = {
        c: torch.randint(0, 256, (1, t_o, HEIGHT, WIDTH, 3), dtype=torch.uint8, generator=generator)
        for c in policy.cameras
    }
    tcp = torch.eye(4)
    tcp[:3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # CAGE's ready pose
    tcp[:3, 3] = torch.tensor([0.4, 0.0, 0.22])
    obs = {K.IMAGES: frames, K.PROPRIO: matrix_to_pose10(tcp, torch.tensor(0.08)).expand(1, t_o, 10)}
    if policy.data_spec.depth_cameras:
        # A table 0.6-1.1 m away, tilted, with a 10 cm box on it: a cloud like a real tabletop scene.
        v, u = torch.meshgrid(torch.arange(HEIGHT), torch.arange(WIDTH), indexing="ij")
        depth = 0.6 + 0.5 * v / HEIGHT
        depth = torch.where((abs(u - 320) < 60) & (abs(v - 300) < 50), depth - 0.1, depth)
        intrinsics = torch.tensor([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
        camera = policy.cameras[0]
        obs[K.DEPTH] = {camera: depth.float().expand(1, t_o, HEIGHT, WIDTH)}
        obs[K.INTRINSICS] = {camera: intrinsics[None]}
    return obs


def timed(fn: Callable[[], object], device: torch.device) -> float:
    """Seconds one call of ``fn`` takes (device work included)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def measure(
    policies: dict[str, DiffusionPolicy], device: torch.device, repeats: int
) -> dict[str, dict[str, list[float]]]:
    """Seconds of each timed `predict_action` call per policy and precision (after one warm-up call)."""
    generator = torch.Generator().manual_seed(0)
    obs = {name: observation(policy, generator) for name, policy in policies.items()}
    results: dict[str, dict[str, list[float]]] = {name: {} for name in policies}
    for precision in ("fp32", "bf16"):
        for round_ in range(repeats + 1):  # round 0 warms up (allocations, kernel selection)
            for name, policy in policies.items():
                bf16 = torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16" else None
                with bf16 or nullcontext():
                    seconds = timed(lambda p=policy, o=obs[name]: p.predict_action(o), device)
                if round_:
                    results[name].setdefault(precision, []).append(seconds)
                print(f"  {name:<10} {precision} round {round_}: {seconds * 1000:8.0f} ms", flush=True)
    return results


def report(samples: dict[str, dict[str, list[float]]], meta: dict) -> tuple[str, dict]:
    """The markdown table (medians) and the JSON record (every sample)."""
    medians = {name: {p: statistics.median(t) for p, t in by.items()} for name, by in samples.items()}
    rows = [
        f"Inference latency per control step (`predict_action`, batch 1, {meta['steps']} DDIM steps), "
        f"{meta['device']}, {meta['threads']} threads, median of {meta['repeats']}, load average "
        f"{meta['load_average_1min']['before']:.1f} -> {meta['load_average_1min']['after']:.1f}.",
        "",
        "| policy | fp32 ms | fp32 / DP | bf16 ms | bf16 / DP | paper (RTX 3090) ms | paper / DP |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, by_precision in medians.items():
        cells = [name]
        for precision in ("fp32", "bf16"):
            seconds = by_precision[precision]
            cells += [f"{seconds * 1000:.0f}", f"{seconds / medians['DP'][precision]:.2f}"]
        cells += [f"{PAPER_MS[name]}", f"{PAPER_MS[name] / PAPER_MS['DP']:.2f}"]
        rows.append("| " + " | ".join(cells) + " |")
    record = {
        **meta,
        "seconds": medians,
        "samples_s": samples,
        "ratio_to_dp": {
            name: {p: s / medians["DP"][p] for p, s in by_precision.items()}
            for name, by_precision in medians.items()
        },
        "paper_ms": PAPER_MS,
    }
    return "\n".join(rows) + "\n", record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per policy and precision")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    load_before = os.getloadavg()
    print(
        "building CAGE (DINOv2-L, LoRA merged), DP (ResNet-50 x 2) and RISE-lite at full size ...", flush=True
    )
    policies = {name: policy.to(device) for name, policy in build_policies().items()}
    samples = measure(policies, device, args.repeats)
    meta = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "repeats": args.repeats,
        "steps": policies["DP"].num_inference_steps,
        "frames": [HEIGHT, WIDTH],
        "load_average_1min": {"before": load_before[0], "after": os.getloadavg()[0]},  # other jobs' load
    }
    table, record = report(samples, meta)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "latency.md").write_text(table)
    (args.out / "latency.json").write_text(json.dumps(record, indent=2))
    print()
    print(table)
    print(f"written: {args.out / 'latency.md'}, {args.out / 'latency.json'}")


if __name__ == "__main__":
    main()
