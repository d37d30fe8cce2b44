"""Inference latency per prediction at full size: the official agent's way against ours, CAGE against DP.

A prediction is one `predict_action` call on a batch of one, inside a rollout that predicts every N control
steps (N = 4: the official agent's; N = 1: a prediction every step, which the temporal ensemble rewards),
timed after the first call (from the second call on, min(N, T_o) frames per camera are new):

- "official way": every frame of the T_o-frame window encoded at every call, one encoder call per frame
  (8 DINOv2-L calls for CAGE's 2 cameras x 4 frames), the condition's keys and values projected again at
  every DDIM step, LoRA merged into per-camera copies (the official agent keeps its peft LoRA unmerged;
  merged is the faster of the two);
- "ours": `prepare_for_inference` as `cage evaluate` and `cage deploy` run it: the frame-token cache (only
  the min(N, T_o) new frames per camera are encoded, all in one call per camera), keys and values once per
  prediction; "ours, one base": LoRA unmerged, every camera's new frames in one call on one shared base;
  "ours, compiled denoiser" (``--compile_denoiser``): also `compile_denoiser` (CUDA graphs on a GPU).

The policies are built at their paper configurations with random weights (timing does not depend on
them). Each round times every setting once, in turn, so that a load change on a shared machine affects all
alike; the table reports medians. In fp32 and under bf16 autocast on a GPU; in fp32 on a CPU unless
asked (``--precision``).

    python benchmarks/latency.py [--repeats 3] [--threads N] [--device cpu] [--out benchmarks/results]
    python benchmarks/latency.py --smoke    # tiny policies, seconds (CI: the script keeps working)
"""

from __future__ import annotations

import os

# On a CPU shared with other jobs, OpenMP threads that spin while a sibling is descheduled make every
# call 5-10x slower and erratic (measured here: DP 7-16 s instead of 1.3 s); waiting passively does not.
# It must be set before torch loads its OpenMP runtime.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from contextlib import contextmanager, nullcontext  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from einops import rearrange  # noqa: E402

from cage import constants as K  # noqa: E402
from cage.data.actions import matrix_to_pose10  # noqa: E402
from cage.policies import CAGE, DP, DiffusionPolicy, RISELite  # noqa: E402

HEIGHT, WIDTH = 480, 640  # raw camera frames, as a RealSense D415 at 640 x 480
PAPER_MS = {"CAGE": 280, "DP": 100, "RISE-lite": 130}  # RTX 3090, 16 denoising steps, a prediction every 4
INTERVALS = (4, 1)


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


def build_policies(smoke: bool) -> dict[str, DiffusionPolicy]:
    """Every setting's policy, ready for inference (see the module docstring)."""
    if smoke:
        tiny = dict(image_size=28, resize_size=32, unet_down_dims=(16, 32), num_inference_steps=2)
        cage = CAGE(backbone="vits14", token_dim=32, perceiver_layers=1, perceiver_heads=2, unet_heads=2,
                    backbone_overrides={"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2},
                    unet_step_embed_dim=32, **tiny)  # fmt: skip
        dp = DP(encoder="cnn", cnn_channels=(8, 8), feature_dim=16, **tiny)
        rise = RISELite(
            num_inference_steps=2,
            unet_down_dims=(16, 32),
            point_channels=(16, 16, 16, 16),
            token_dim=32,
            transformer_heads=2,
            encoder_layers=1,
            ff_dim=32,
            unet_step_embed_dim=16,
        )
    else:
        # "vitl14": DINOv2-L's architecture with random weights (no download).
        cage, dp, rise = CAGE(backbone="vitl14"), DP(), RISELite()
    for policy in (cage, dp, rise):
        policy.eval()
    shared = copy.deepcopy(cage)
    policies = {"CAGE": cage, "CAGE, one base": shared, "DP": dp, "RISE-lite": rise}
    for name, policy in policies.items():
        if name == "CAGE, one base":
            policy.prepare_for_inference(merge_lora=False)
        else:
            policy.prepare_for_inference()  # CAGE: LoRA merged into per-camera copies, as from_pretrained
    # RISE-lite maps its camera-frame actions to the base with the training data's calibration.
    calibration = look_at([0.2, 0.0, 0.9], [0.525, 0.0, 0.0])
    policies["RISE-lite"].data_manifest = {"cameras": {"fixed": {"camera_to_base": calibration}}}
    policies["RISE-lite"].action_codec.set_bounds([-0.5, -0.5, 0.0], [0.5, 0.5, 1.0], 0.11)
    return policies


def observations(policy: DiffusionPolicy, interval: int, seed: int) -> Iterator[dict]:
    """A rollout's observations of batch 1, one per prediction every ``interval`` control steps: the last
    T_o raw frames per camera (new random frames each step), TCP poses and, for RGB-D, depth."""
    generator = torch.Generator().manual_seed(seed)
    t_o = policy.obs_horizon
    tcp = torch.eye(4)
    tcp[:3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # CAGE's ready pose
    tcp[:3, 3] = torch.tensor([0.4, 0.0, 0.22])
    proprio = matrix_to_pose10(tcp, torch.tensor(0.08)).expand(1, t_o, 10)
    history = {c: [] for c in policy.cameras}
    step = 0
    while True:
        for frames in history.values():
            frames.append(torch.randint(0, 256, (HEIGHT, WIDTH, 3), dtype=torch.uint8, generator=generator))
            del frames[:-t_o]
        if step % interval == 0:
            images = {c: torch.stack([f[0]] * (t_o - len(f)) + f)[None] for c, f in history.items()}
            obs = {K.IMAGES: images, K.PROPRIO: proprio}
            if policy.data_spec.depth_cameras:
                obs.update(_depth(policy.cameras[0], t_o))
            yield obs
        step += 1


def _depth(camera: str, t_o: int) -> dict:
    """A table 0.6-1.1 m away, tilted, with a 10 cm box on it: a cloud like a real tabletop scene."""
    v, u = torch.meshgrid(torch.arange(HEIGHT), torch.arange(WIDTH), indexing="ij")
    depth = 0.6 + 0.5 * v / HEIGHT
    depth = torch.where((abs(u - 320) < 60) & (abs(v - 300) < 50), depth - 0.1, depth)
    intrinsics = torch.tensor([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    return {
        K.DEPTH: {camera: depth.float().expand(1, t_o, HEIGHT, WIDTH)},
        K.INTRINSICS: {camera: intrinsics[None]},
    }


@contextmanager
def official_way(policy: DiffusionPolicy) -> Iterator[None]:
    """Run ``policy`` as the official agent: no token cache, one encoder call per frame, the condition's
    keys and values projected at every denoising step."""
    cache, encoder = policy.token_cache, policy.encoder

    def encode_each_frame(images: dict[str, torch.Tensor]) -> torch.Tensor:
        tokens = {
            c: torch.stack([encoder.encode_frames({c: frame[None]})[c][0] for frame in rearrange(
                f, "b t c h w -> (b t) c h w")]) for c, f in images.items()
        }  # fmt: skip
        batch = next(iter(images.values())).shape[0]
        return torch.stack(
            [rearrange(tokens[c], "(b t) l d -> b t l d", b=batch) for c in encoder.cameras], dim=1
        )

    policy.token_cache = None
    policy.image_tokens = encode_each_frame
    policy.fix_condition = lambda cond: cond
    try:
        yield
    finally:
        policy.token_cache = cache
        del policy.image_tokens, policy.fix_condition


def timed(fn: Callable[[], object], device: torch.device) -> float:
    """Seconds one call of ``fn`` takes (device work included)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def settings(policies: dict[str, DiffusionPolicy]) -> dict[str, tuple[DiffusionPolicy, bool]]:
    """Row name -> (policy, run the official way)."""
    rows = {
        "CAGE, official way": (policies["CAGE"], True),
        "CAGE, ours": (policies["CAGE"], False),
        "CAGE, ours, one base": (policies["CAGE, one base"], False),
        "DP, official way": (policies["DP"], True),
        "DP, ours": (policies["DP"], False),
        "RISE-lite": (policies["RISE-lite"], False),
    }
    for name in ("CAGE", "DP"):
        if f"{name}, compiled denoiser" in policies:
            rows[f"{name}, ours, compiled denoiser"] = (policies[f"{name}, compiled denoiser"], False)
    return rows


def measure(
    policies: dict[str, DiffusionPolicy], device: torch.device, repeats: int, precisions: list[str]
) -> dict[str, dict[str, list[float]]]:
    """Seconds of each timed call per setting, precision and interval, once each history is full."""
    rows = settings(policies)
    results: dict[str, dict[str, list[float]]] = {name: {} for name in rows}
    for precision in precisions:
        for policy, _ in rows.values():  # what `cage evaluate / deploy --precision` run
            policy.set_inference_precision("bf16-mixed" if precision == "bf16" else "32-true")
        for interval in INTERVALS:
            key = f"{precision}, N={interval}"
            streams = {name: observations(policy, interval, seed=0) for name, (policy, _) in rows.items()}
            for policy, _ in rows.values():
                policy.reset()
            # The first call warms up (allocations, kernel selection; a compiled denoiser compiles, and
            # CUDA graphs are recorded at its second and third calls); from then on each call sees
            # min(N, T_o) new frames per camera, as in a rollout.
            warm = 3 if any("compiled" in name for name in rows) else 1
            for round_ in range(warm + repeats):
                for name, (policy, official) in rows.items():
                    obs = next(streams[name])
                    with official_way(policy) if official else nullcontext():
                        seconds = timed(lambda p=policy, o=obs: p.predict_action(o), device)
                    if round_ >= warm:
                        results[name].setdefault(key, []).append(seconds)
                    print(f"  {name:<22} {key} call {round_}: {seconds * 1000:8.0f} ms", flush=True)
    return results


def report(samples: dict[str, dict[str, list[float]]], meta: dict) -> tuple[str, dict]:
    """The markdown table (medians, ratios) and the JSON record (every sample)."""
    medians = {name: {k: statistics.median(t) for k, t in by.items()} for name, by in samples.items()}
    keys = list(medians["CAGE, official way"])
    load = meta["load_average_1min"]
    rows = [
        f"Inference latency per prediction (`predict_action`, batch 1, {meta['steps']} DDIM steps, a "
        f"prediction every N control steps), {meta['device']}, {meta['threads']} threads, median of "
        f"{meta['repeats']}, load average {load['before']:.1f} -> {load['after']:.1f}.",
        "",
        "| setting | " + " | ".join(f"{k} ms" for k in keys) + " |",
        "|---|" + "---:|" * len(keys),
    ]
    for name, by_key in medians.items():
        rows.append(f"| {name} | " + " | ".join(f"{by_key[k] * 1000:.0f}" for k in keys) + " |")
    ratios = {
        "CAGE ours / official way": {
            k: medians["CAGE, ours"][k] / medians["CAGE, official way"][k] for k in keys
        },
        "CAGE ours, one base / official way": {
            k: medians["CAGE, ours, one base"][k] / medians["CAGE, official way"][k] for k in keys
        },
        "CAGE / DP (ours)": {k: medians["CAGE, ours"][k] / medians["DP, ours"][k] for k in keys},
        "CAGE / DP (official way)": {
            k: medians["CAGE, official way"][k] / medians["DP, official way"][k] for k in keys
        },
    }
    for name in ("CAGE", "DP"):
        if f"{name}, ours, compiled denoiser" in medians:
            ratios[f"{name} ours, compiled denoiser / ours"] = {
                k: medians[f"{name}, ours, compiled denoiser"][k] / medians[f"{name}, ours"][k] for k in keys
            }
    rows += ["", "| ratio | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, by_key in ratios.items():
        rows.append(f"| {name} | " + " | ".join(f"{by_key[k]:.2f}" for k in keys) + " |")
    rows.append(f"\nPaper (RTX 3090, N = 4): CAGE {PAPER_MS['CAGE']} ms, DP {PAPER_MS['DP']} ms "
                f"({PAPER_MS['CAGE'] / PAPER_MS['DP']:.1f}x), RISE {PAPER_MS['RISE-lite']} ms.")  # fmt: skip
    record = {**meta, "seconds": medians, "samples_s": samples, "ratios": ratios, "paper_ms": PAPER_MS}
    return "\n".join(rows) + "\n", record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per setting, precision and N")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument(
        "--smoke", action="store_true", help="tiny policies: checks the script, times nothing"
    )
    parser.add_argument(
        "--precision", nargs="+", choices=("fp32", "bf16"), default=None,
        help="default: fp32 and bf16 on a GPU; fp32 alone on a CPU (without AVX-512 BF16 / AMX, bf16 is "
        "emulated there and times nothing a deployment would use)",
    )  # fmt: skip
    parser.add_argument(
        "--compile_denoiser", action="store_true",
        help="also time CAGE and DP with `compile_denoiser` (CUDA graphs on a GPU; on a CPU a full-size "
        "compile takes minutes and gains nothing measurable)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    precisions = args.precision or (["fp32", "bf16"] if device.type == "cuda" or args.smoke else ["fp32"])
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    load_before = os.getloadavg()
    print("building CAGE (DINOv2-L), DP (ResNet-50 x 2) and RISE-lite at full size ...", flush=True)
    policies = {name: policy.to(device) for name, policy in build_policies(args.smoke).items()}
    if args.compile_denoiser:  # on the device already: the mode (CUDA graphs or not) follows it
        for name in ("CAGE", "DP"):
            policies[f"{name}, compiled denoiser"] = copy.deepcopy(policies[name])
            policies[f"{name}, compiled denoiser"].compile_denoiser()
    samples = measure(policies, device, args.repeats, precisions)
    meta = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "repeats": args.repeats,
        "smoke": args.smoke,
        "compile_denoiser": args.compile_denoiser,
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
    main(sys.argv[1:])
