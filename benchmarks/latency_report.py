"""The latency benchmark's report (`latency.py`): medians, ratios and where a call's time goes, as markdown
tables and a JSON record of every call."""

from __future__ import annotations

import statistics
from collections.abc import Callable

from machine import describe

PAPER_MS = {"CAGE": 280, "DP": 100, "RISE-lite": 130}  # RTX 3090, 16 denoising steps, a prediction every 4

Calls = dict[str, dict[str, list[dict[str, float]]]]  # setting -> "fp32, N=4" -> one dict per timed call


def parts(call: dict[str, float]) -> dict[str, float]:
    """A call's seconds in: the encoder, the rest of the observation encoding (CAGE's perceiver, DP's
    projection), the denoiser's calls, and everything else (preprocessing the raw frames, what is fixed
    of the condition for all steps, DDIM's updates, decoding the actions)."""
    return {
        "encoder": call["encoder"],
        "rest of the observation encoding": call["observation encoding"] - call["encoder"],
        "denoiser": call["denoiser"],
        "the rest": call["wall"] - call["observation encoding"] - call["denoiser"],
    }


def part_medians(calls: list[dict[str, float]]) -> dict[str, float]:
    """The median of each of `parts` over ``calls``."""
    split = [parts(call) for call in calls]
    return {part: statistics.median(s[part] for s in split) for part in split[0]}


def medians(calls: Calls, of: Callable[[dict[str, float]], float]) -> dict[str, dict[str, float]]:
    return {
        name: {k: statistics.median(map(of, c)) for k, c in by_key.items()} for name, by_key in calls.items()
    }


def ratios(seconds: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    pairs = {
        "CAGE ours / official way": ("CAGE, ours", "CAGE, official way"),
        "CAGE ours, one base / official way": ("CAGE, ours, one base", "CAGE, official way"),
        "CAGE / DP (ours)": ("CAGE, ours", "DP, ours"),
        "CAGE / DP (official way)": ("CAGE, official way", "DP, official way"),
        "CAGE ours / ours, bf16 by autocast alone": ("CAGE, ours", "CAGE, ours, bf16 by autocast alone"),
    }
    for name in ("CAGE", "DP"):
        if f"{name}, ours, compiled denoiser" in seconds:
            pairs[f"{name} ours, compiled denoiser / ours"] = (
                f"{name}, ours, compiled denoiser",
                f"{name}, ours",
            )
    return {
        ratio: {k: seconds[top][k] / seconds[bottom][k] for k in seconds[bottom]}
        for ratio, (top, bottom) in pairs.items()
        if top in seconds and bottom in seconds  # the bf16-only row: not in an fp32-only run
    }


def report(calls: Calls, meta: dict) -> tuple[str, dict]:
    """The markdown tables (medians, ratios, phases) and the JSON record (every call)."""
    wall, cpu = medians(calls, lambda c: c["wall"]), medians(calls, lambda c: c["cpu"])
    by_phase = {name: {k: part_medians(cs) for k, cs in by_key.items()} for name, by_key in calls.items()}
    keys = list(wall["CAGE, official way"])
    header, rule = "| {} | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)

    def ratio_rows(by_ratio: dict[str, dict[str, float]]) -> list[str]:
        return [f"| {name} | " + " | ".join(f"{v[k]:.2f}" if k in v else "-" for k in keys) + " |"
                for name, v in by_ratio.items()]  # fmt: skip

    rows = [
        f"Inference latency per prediction (`predict_action`, batch 1, {meta['steps']} DDIM steps, a "
        f"prediction every N control steps), {meta['device']}, {meta['threads']} threads (OpenMP wait policy "
        f"{meta['omp_wait_policy']}), median of {meta['repeats']}; {describe(meta['machine'])}.",
        "",
        header.format("setting, ms"),
        rule,
        *(
            f"| {name} | " + " | ".join(f"{v[k] * 1000:.0f}" if k in v else "-" for k in keys) + " |"
            for name, v in wall.items()
        ),
        "",
        header.format("ratio of seconds"),
        rule,
        *ratio_rows(ratios(wall)),
    ]
    if meta["device_type"] == "cpu":
        rows += [
            "",
            "The same ratios of the calls' CPU time (all threads), which leaves out what the host takes:",
            "",
            header.format("ratio of CPU time"),
            rule,
            *ratio_rows(ratios(cpu)),
        ]
    rows += ["", "Where a call's time goes (medians, ms: encoder / rest of the observation encoding / "
             "denoiser, all DDIM steps / the rest):", "", header.format("setting"), rule]  # fmt: skip
    for name in ("CAGE, official way", "CAGE, ours", "DP, ours"):
        cells = [" / ".join(f"{v * 1000:.0f}" for v in by_phase[name][k].values()) for k in keys]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    rows.append(f"\nPaper (RTX 3090, N = 4): CAGE {PAPER_MS['CAGE']} ms, DP {PAPER_MS['DP']} ms "
                f"({PAPER_MS['CAGE'] / PAPER_MS['DP']:.1f}x), RISE {PAPER_MS['RISE-lite']} ms.")  # fmt: skip
    record = {
        **meta,
        "seconds": wall,
        "cpu_seconds": cpu,
        "ratios": ratios(wall),
        "cpu_time_ratios": ratios(cpu),
        "phases_s": by_phase,
        "calls": calls,
        "paper_ms": PAPER_MS,
    }
    return "\n".join(rows) + "\n", record
