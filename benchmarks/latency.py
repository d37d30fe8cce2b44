"""Inference latency per prediction at full size: the official agent's way against ours, CAGE against DP.

A prediction is one `predict_action` call on a batch of one, inside a rollout that predicts every N control
steps (N = 4: the official agent's; N = 1: a prediction every step, which the temporal ensemble rewards),
timed after the first call (from the second call on, min(N, T_o) frames per camera are new):

- "official way": every frame of the T_o-frame window encoded at every call, one encoder call per frame
  (8 DINOv2-L calls for CAGE's 2 cameras x 4 frames), the condition's keys and values (CAGE) or FiLM
  projections (DP) computed again at every DDIM step, the UNets' convolutions on nn.Conv1d's own path
  (the official code's), LoRA merged into per-camera copies (the official agent keeps its peft LoRA
  unmerged; merged is the faster of the two);
- "ours": `prepare_for_inference` as `cage evaluate` and `cage deploy` run it: the frame-token cache (only
  the min(N, T_o) new frames per camera are encoded, all in one call per camera), keys and values or FiLM
  projections of the condition once per prediction, the few-row convolutions as one matrix product on a
  CPU (`cage.nn.Conv1d`); "ours, one base": LoRA unmerged, every camera's new frames in one call on one
  shared base;
  "ours, compiled denoiser" (``--compile_denoiser``): also `compile_denoiser` (CUDA graphs on a GPU);
  "ours, bf16 by autocast alone" (bf16 only): without the bf16 weight copies (`Bf16Weights`), autocast
  casting every weight at every prediction.

The policies are built at their paper configurations with random weights (timing does not depend on
them). Each round times every setting once, in turn, so that a load change on a shared machine affects all
alike; the table reports medians, the ratios also of the calls' CPU time on a CPU (a virtual machine's
host can take half of its CPU time for a while: wall seconds count that, a guest's CPU time does not), and
where a call's time goes (encoder, the rest of the observation encoding, the denoiser's calls, the rest).
In fp32 and under bf16 autocast on a GPU and on a CPU that computes in bf16 (AVX-512 BF16, AMX); in fp32
alone on other CPUs unless asked (``--precision``).

    python benchmarks/latency.py [--repeats 3] [--threads N] [--device cpu] [--out benchmarks/results]
    python benchmarks/latency.py --smoke    # tiny policies, seconds (CI: the script keeps working)
"""

from __future__ import annotations

import os

# On a CPU shared with other jobs, OpenMP threads that spin while a sibling is descheduled make every
# call 5-10x slower and erratic (measured here: DP 7-16 s instead of 1.3 s); waiting passively does not,
# but on a quiet machine it makes the denoiser's many small calls slower (CAGE's Attn-UNet ~35 %:
# benchmarks/denoiser.py keeps the default). OMP_WAIT_POLICY in the environment wins; it must be set
# before torch loads its OpenMP runtime.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from contextlib import contextmanager, nullcontext  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from einops import rearrange  # noqa: E402

from cage import constants as K  # noqa: E402
from cage.data.actions import matrix_to_pose10  # noqa: E402
from cage.nn.conv import stock_convolutions  # noqa: E402
from cage.policies import CAGE, DP, DiffusionPolicy, RISELite  # noqa: E402

from latency_report import report  # noqa: E402
from machine import RunConditions, cpu_has_native_bf16, cpu_name  # noqa: E402

HEIGHT, WIDTH = 480, 640  # raw camera frames, as a RealSense D415 at 640 x 480
INTERVALS = (4, 1)


def look_at(position: list[float], target: list[float]) -> list[list[float]]:
    """Camera-to-base pose of a camera at ``position`` looking at ``target``, image right = base +y."""
    position_, target_ = np.asarray(position), np.asarray(target)
    z = (target_ - position_) / np.linalg.norm(target_ - position_)
    x = np.array([0.0, 1.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.stack([x, np.cross(z, x), z], axis=1), position_
    return pose.tolist()


def build_policies(smoke: bool, bf16: bool = True) -> dict[str, DiffusionPolicy]:
    """Every setting's policy, ready for inference (see the module docstring); ``bf16``: with the bf16
    rows' own."""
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
    policies = {"CAGE": cage, "CAGE, one base": copy.deepcopy(cage), "DP": dp, "RISE-lite": rise}
    if bf16:
        policies["CAGE, autocast alone"] = copy.deepcopy(cage)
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
    keys and values or FiLM projections computed at every denoising step, nn.Conv1d's convolutions."""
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
        with stock_convolutions(policy):
            yield
    finally:
        policy.token_cache = cache
        del policy.image_tokens, policy.fix_condition


def timed(fn: Callable[[], object], device: torch.device) -> tuple[float, float]:
    """Seconds one call of ``fn`` takes (device work included), and the CPU seconds of this process's
    threads in it: a guest's CPU time leaves out what the hypervisor takes, its wall time does not."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start, cpu_start = time.perf_counter(), time.process_time()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start, time.process_time() - cpu_start


@contextmanager
def phase_timer(policy: DiffusionPolicy, device: torch.device) -> Iterator[dict[str, float]]:
    """Seconds spent, while inside, in the image encoder (token cache included), in the whole observation
    encoding (the encoder, then e.g. CAGE's perceiver) and in the denoiser's calls (all DDIM steps); filled
    in on leaving. On a GPU from CUDA events, so that the calls timed stay unsynchronized."""
    attributes = {  # phase -> the policy's attribute whose calls it times
        "encoder": "image_tokens",
        "observation encoding": "encode_observations",
        "denoiser": "compiled_denoiser" if policy.compiled_denoiser else "predict_noise",
    }
    spent = dict.fromkeys(attributes, 0.0)
    events: list[tuple[str, torch.cuda.Event, torch.cuda.Event]] = []
    own = {a: policy.__dict__[a] for a in attributes.values() if a in policy.__dict__}  # official_way's

    def timing(phase: str, fn: Callable) -> Callable:
        def timed_call(*args: object, **kwargs: object) -> object:
            if device.type == "cuda":
                begin, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                begin.record()
                out = fn(*args, **kwargs)
                end.record()
                events.append((phase, begin, end))
                return out
            start = time.perf_counter()
            out = fn(*args, **kwargs)
            spent[phase] += time.perf_counter() - start
            return out

        return timed_call

    for phase, attribute in attributes.items():
        setattr(policy, attribute, timing(phase, getattr(policy, attribute)))
    try:
        yield spent
    finally:
        for attribute in attributes.values():
            if attribute in own:
                setattr(policy, attribute, own[attribute])
            else:
                delattr(policy, attribute)
        if events:
            torch.cuda.synchronize(device)
            for phase, begin, end in events:
                spent[phase] += begin.elapsed_time(end) / 1000


def settings(policies: dict[str, DiffusionPolicy]) -> dict[str, tuple[DiffusionPolicy, str]]:
    """Row name -> (policy, way: "official", "ours" or "autocast alone": in bf16, autocast casting each
    weight at each prediction, as before `Bf16Weights`; not run in fp32)."""
    rows = {
        "CAGE, official way": (policies["CAGE"], "official"),
        "CAGE, ours": (policies["CAGE"], "ours"),
        "CAGE, ours, one base": (policies["CAGE, one base"], "ours"),
        "DP, official way": (policies["DP"], "official"),
        "DP, ours": (policies["DP"], "ours"),
        "RISE-lite": (policies["RISE-lite"], "ours"),
    }
    if "CAGE, autocast alone" in policies:
        rows["CAGE, ours, bf16 by autocast alone"] = (policies["CAGE, autocast alone"], "autocast alone")
    for name in ("CAGE", "DP"):
        if f"{name}, compiled denoiser" in policies:
            rows[f"{name}, ours, compiled denoiser"] = (policies[f"{name}, compiled denoiser"], "ours")
    return rows


def measure(
    policies: dict[str, DiffusionPolicy], device: torch.device, repeats: int, precisions: list[str]
) -> dict[str, dict[str, list[dict[str, float]]]]:
    """Setting -> precision and interval -> each timed call, once each history is full: its seconds
    (``wall``), its CPU seconds (``cpu``) and its phases' seconds (`phase_timer`)."""
    calls: dict[str, dict[str, list[dict[str, float]]]] = {name: {} for name in settings(policies)}
    for precision in precisions:
        rows = {
            n: r for n, r in settings(policies).items() if precision == "bf16" or r[1] != "autocast alone"
        }
        for policy, way in rows.values():  # what `cage evaluate / deploy --precision` run
            policy.set_inference_precision("bf16-mixed" if precision == "bf16" else "32-true")
            if way == "autocast alone":
                policy.bf16_weights = SimpleNamespace(swapped_in=nullcontext)  # no copies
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
                for name, (policy, way) in rows.items():
                    obs = next(streams[name])
                    with (
                        official_way(policy) if way == "official" else nullcontext(),
                        phase_timer(policy, device) as spent,
                    ):
                        wall, cpu = timed(lambda p=policy, o=obs: p.predict_action(o), device)
                    if round_ >= warm:
                        calls[name].setdefault(key, []).append({"wall": wall, "cpu": cpu, **spent})
                    print(
                        f"  {name:<22} {key} call {round_}: {wall * 1000:8.0f} ms, CPU {cpu:6.1f} s",
                        flush=True,
                    )
    return calls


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
        help="default: fp32 and bf16 on a GPU and on a CPU with AVX-512 BF16 or AMX; fp32 alone on other "
        "CPUs (bf16 is emulated there and times nothing a deployment would use)",
    )  # fmt: skip
    parser.add_argument(
        "--compile_denoiser", action="store_true",
        help="also time CAGE and DP with `compile_denoiser` (CUDA graphs on a GPU; on a CPU a full-size "
        "compile takes minutes and gains nothing measurable)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    native_bf16 = device.type == "cuda" or (device.type == "cpu" and cpu_has_native_bf16())
    precisions = args.precision or (["fp32", "bf16"] if native_bf16 or args.smoke else ["fp32"])
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    conditions = RunConditions()
    print("building CAGE (DINOv2-L), DP (ResNet-50 x 2) and RISE-lite at full size ...", flush=True)
    policies = {
        name: policy.to(device) for name, policy in build_policies(args.smoke, "bf16" in precisions).items()
    }
    if args.compile_denoiser:  # on the device already: the mode (CUDA graphs or not) follows it
        for name in ("CAGE", "DP"):
            policies[f"{name}, compiled denoiser"] = copy.deepcopy(policies[name])
            policies[f"{name}, compiled denoiser"].compile_denoiser()
    calls = measure(policies, device, args.repeats, precisions)
    meta = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name(),
        "device_type": device.type,
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ["OMP_WAIT_POLICY"],
        "torch": torch.__version__,
        "repeats": args.repeats,
        "smoke": args.smoke,
        "compile_denoiser": args.compile_denoiser,
        "steps": policies["DP"].num_inference_steps,
        "frames": [HEIGHT, WIDTH],
        "machine": conditions.record(),  # the CPU's load and the host's share of it while this ran
    }
    table, record = report(calls, meta)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "latency.md").write_text(table)
    (args.out / "latency.json").write_text(json.dumps(record, indent=2))
    print()
    print(table)
    print(f"written: {args.out / 'latency.md'}, {args.out / 'latency.json'}")


if __name__ == "__main__":
    main(sys.argv[1:])
