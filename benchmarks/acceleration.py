"""Reuse as acceleration, measured: baseline, TTF, VLA-Cache, VLA-Cache + TTF and ttf-kqv in one run.

    .venv/bin/python benchmarks/acceleration.py [--size mid] [--threads 1] [--json out.json]
    .venv/bin/python benchmarks/acceleration.py --record     # re-record the LIBERO frames (needs LIBERO)

One episode over a short real LIBERO frame sequence (libero_object task 0, init state 0, a smooth
scripted arm motion, frames through `preprocess_libero_frame(..., center_crop=True)`), stored in
`benchmarks/data/libero_object_t0_frames.npz` so no simulator is needed. Every setting runs on the same
random-weight model and the same frames, interleaved frame by frame (the order rotates) so machine
noise hits all alike. Per step we record the wall time, the prefill time, the FLOPs counted by
`ttf_vla.measure.flops` (measured: every executed matmul), and whether the action equals the baseline's.

Ratios are baseline / setting (> 1 = faster or fewer FLOPs), from medians over steps, and from means
(totals) over steps. With K = 3, two steps in three are non-keyframes, so a median over steps is a
non-keyframe step; the mean includes the keyframes' full cost. The step tail (p50 / p90 / p99 / max, nearest
rank over the steps after step 0, which is a full step in every setting; with 39 steps p99 is the worst one) and
the largest FLOPs after step 0 show the keyframe spikes that `refresh=rolling` removes; the real-time goals
are checked at the end of the table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ttf_vla.measure.latency import tail_latency
from ttf_vla.models.openvla.tiny import random_checkpoint
from ttf_vla.policies import Observation, OpenVLAPolicy

FRAMES = Path(__file__).parent / "data" / "libero_object_t0_frames.npz"
SETTINGS = [
    "off", "libero", "libero:refresh=rolling", "vla-cache", "vla-cache:entropy_every=8", "vla-cache+ttf",
    "ttf-kqv", "ttf-kqv:refresh=rolling", "ttf-kqv:towers=1", "ttf-kqv:towers=1,refresh=rolling",
]
UNNORM_KEY = "libero_object_no_noops"


def record_frames(path: Path = FRAMES, steps: int = 40) -> None:
    """Roll out a smooth scripted motion in libero_object task 0 and store the processed frames."""
    from ttf_vla.envs.libero import LiberoEnv
    from ttf_vla.envs.preprocess import preprocess_libero_frame
    from ttf_vla.envs.simulator import check_simulator

    simulator = check_simulator()  # frames of the benchmark's renderer only
    env = LiberoEnv("libero_object", 0)
    try:
        obs = env.reset(0)
        frames = []
        for t in range(steps):
            frames.append(preprocess_libero_frame(env.frame(obs), center_crop=True))
            action = [0.25 * np.sin(t / 7.0), 0.25 * np.cos(t / 9.0) - 0.1, -0.15, 0.0, 0.0, 0.0, -1.0]
            obs, _done = env.step(np.asarray(action))
        instruction = env.instruction
    finally:
        env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, frames=np.stack(frames), instruction=np.array(instruction),
                        simulator=np.array(json.dumps(simulator, sort_keys=True)))
    print(f"wrote {len(frames)} frames to {path} ({path.stat().st_size / 1e6:.1f} MB)")


def label_for(setting: str, layers: int) -> str:
    """The presets read layer 15 of 32; a shallower decoder reads the layer at the same relative depth."""
    if setting == "off" or layers > 15:
        return setting
    sep = "," if ":" in setting else ":"
    return f"{setting}{sep}layer={round(15 / 32 * layers)}"


def bench(size: str, frames: np.ndarray, instruction: str, settings: list[str], warmup: int) -> dict:
    checkpoint = random_checkpoint(size)
    layers = checkpoint.model.config.text.num_hidden_layers
    labels = [label_for(s, layers) for s in settings]
    policies = [OpenVLAPolicy(checkpoint, setting=label) for label in labels]
    for frame in frames[:warmup]:  # one-off start-up costs, then a fresh episode
        for policy in policies:
            policy.infer(Observation({"primary": frame}, instruction, unnorm_key=UNNORM_KEY))
    for policy in policies:
        policy.reset()
    steps = {label: [] for label in labels}
    for i, frame in enumerate(frames):
        order = list(range(len(policies)))
        order = order[i % len(order):] + order[: i % len(order)]
        for j in order:
            policies[j].infer(Observation({"primary": frame}, instruction, unnorm_key=UNNORM_KEY))
        for label, policy in zip(labels, policies):
            r = policy.last
            steps[label].append(
                dict(ms=r.ms, prefill_ms=r.phase_ms.get("prefill", 0.0), flops=r.flops, probe_flops=r.flops_by_phase.get("probe", 0),
                     prefill_flops=r.flops_by_phase.get("prefill", 0) + r.flops_by_phase.get("probe", 0),
                     tokens=r.token_ids, keyframe=r.is_keyframe, kv=len(r.kv_reused))
            )
    base = steps[labels[0]]
    rows = []
    for label, policy in zip(labels, policies):
        s = steps[label]

        def ratio(key, how):
            return how([b[key] for b in base]) / how([x[key] for x in s])

        rows.append(dict(
            setting=label,
            step_ms=statistics.median(x["ms"] for x in s),
            step_speedup=ratio("ms", statistics.median),
            step_speedup_mean=ratio("ms", statistics.fmean),
            prefill_ms=statistics.median(x["prefill_ms"] for x in s),
            prefill_speedup=ratio("prefill_ms", statistics.median),
            prefill_speedup_mean=ratio("prefill_ms", statistics.fmean),
            step_tail_ms=tail_latency(x["ms"] for x in s),
            steady_tail_ms=tail_latency(x["ms"] for x in s[1:]),  # step 0 is a full step in every setting
            gflops=statistics.fmean(x["flops"] for x in s) / 1e9,
            gflops_without_probes=statistics.fmean(x["flops"] - x["probe_flops"] for x in s) / 1e9,
            max_gflops_after_first=max(x["flops"] for x in s[1:]) / 1e9 if len(s) > 1 else None,
            flop_ratio=ratio("flops", statistics.fmean),
            prefill_flop_ratio=ratio("prefill_flops", statistics.fmean),
            same_action=statistics.fmean(float(x["tokens"] == b["tokens"]) for x, b in zip(s, base)),
            fusion_rate=policy.stats.fusion_rate,
            kv_reuse_rate=statistics.fmean(x["kv"] for x in s) / checkpoint.model.num_patches,
        ))
    params = sum(p.numel() for p in checkpoint.model.parameters())
    return dict(size=size, params_M=round(params / 1e6, 1), steps=len(frames), threads=torch.get_num_threads(), rows=rows)


def format_table(result: dict) -> str:
    lines = [
        f"{result['size']} model ({result['params_M']}M params, random weights), {result['steps']} LIBERO frames, "
        f"{result['threads']} thread(s); speed-ups = baseline / setting (median over steps; mean in brackets); "
        "step tail = nearest rank over the steps",
        "",
        "| setting | step ms | step speed-up | step p50 / p90 / p99 / max ms (steps > 0) | prefill ms | prefill speed-up | GFLOPs/step "
        "| GFLOPs/step without the attention probes | max GFLOPs (steps > 0) | FLOPs: baseline/setting (all / prefill) "
        "| same action as baseline | fusion rate | K/V reuse rate |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        tail = " / ".join(f"{r['steady_tail_ms'][k]:.0f}" for k in ("p50", "p90", "p99", "max"))
        lines.append(
            f"| {r['setting']} | {r['step_ms']:.0f} | {r['step_speedup']:.2f}x ({r['step_speedup_mean']:.2f}x) | {tail} | "
            f"{r['prefill_ms']:.0f} | {r['prefill_speedup']:.2f}x ({r['prefill_speedup_mean']:.2f}x) | {r['gflops']:.1f} | "
            f"{r['gflops_without_probes']:.1f} | {r['max_gflops_after_first']:.1f} | "
            f"{r['flop_ratio']:.2f}x / {r['prefill_flop_ratio']:.2f}x | {r['same_action']:.0%} | {r['fusion_rate']:.1%} | "
            f"{r['kv_reuse_rate']:.1%} |"
        )
    lines += ["", *goal_lines(result["rows"])]
    return "\n".join(lines)


def goal_lines(rows: list[dict]) -> list[str]:
    """The real-time goals (docs/acceleration.md), checked on this run's rows where both sides ran."""
    by_name = {r["setting"].split(",layer=")[0].split(":layer=")[0]: r for r in rows}
    base = rows[0]
    checks = []
    rolling, towers = by_name.get("ttf-kqv:refresh=rolling"), by_name.get("ttf-kqv:towers=1,refresh=rolling")
    if rolling:
        checks.append((f"ttf-kqv:refresh=rolling mean step speed-up {rolling['step_speedup_mean']:.2f}x >= 1.4x",
                       rolling["step_speedup_mean"] >= 1.4))
        checks.append((f"ttf-kqv:refresh=rolling p99 step after step 0 {rolling['steady_tail_ms']['p99']:.0f} ms < baseline "
                       f"median {base['step_ms']:.0f} ms", rolling["steady_tail_ms"]["p99"] < base["step_ms"]))
    if towers:
        checks.append((f"ttf-kqv:towers=1,refresh=rolling mean step speed-up {towers['step_speedup_mean']:.2f}x >= 1.6x",
                       towers["step_speedup_mean"] >= 1.6))
    for r in rows[1:]:
        if "refresh=rolling" in r["setting"] and r["setting"].startswith("ttf-kqv"):  # plain TTF saves no FLOPs
            checks.append((f"{r['setting']} max GFLOPs after step 0 {r['max_gflops_after_first']:.1f} < baseline's "
                           f"{base['max_gflops_after_first']:.1f}", r["max_gflops_after_first"] < base["max_gflops_after_first"]))
    return [f"- {'met' if ok else 'MISSED'}: {text}" for text, ok in checks]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="mid", choices=["tiny", "mid"])
    parser.add_argument("--settings", default=";".join(SETTINGS), help="labels separated by ';', the first is the baseline")
    parser.add_argument("--steps", type=int, default=None, help="use the first N recorded frames")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="also write the result here")
    parser.add_argument("--record", action="store_true", help="re-record the LIBERO frame sequence and exit")
    args = parser.parse_args()
    if args.record:
        record_frames()
        return 0
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    data = np.load(FRAMES)
    frames = data["frames"][: args.steps]
    instruction = str(data["instruction"])
    settings = [s.strip() for s in args.settings.split(";") if s.strip()]
    start = time.perf_counter()
    result = bench(args.size, frames, instruction, settings, args.warmup)
    print(format_table(result))
    print(f"({time.perf_counter() - start:.0f} s)", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
