"""pi0 queries off / TTF / ttf-kqv on one random pi0: time, counted FLOPs by phase, fusion, and how far K/V reuse
moves the chunk. One run, the settings interleaved frame by frame.

    .venv/bin/python benchmarks/pi0_query.py [--size mid] [--frames 18] [--threads 1] [--json out.json]

A query is SigLIP on both cameras, the projector, the prefix through PaliGemma's Gemma (816 rows: 3 camera slots
of 256, the third masked, and 48 prompt slots) and the 10 Euler steps of the suffix. Frames: the recorded LIBERO
sequence of `benchmarks/data/` as the third-person view; the wrist view is that frame flipped and shifted 5 px
further at every query (the hand moves, so nearly every wrist patch changes). Each setting is its own
`Pi0Policy` with the same seed, so every query of every setting draws the same flow noise: chunks are comparable.

Per setting: ms per query (`policy.last.ms`, read on the device's clock after it finished) median / p90 / p99
over the queries after the first, and the median over the queries that are not keyframes (the same ones in every
setting), GFLOPs per query by phase (`ttf_vla.measure.flops`, every executed matmul;
mean over all queries, keyframes included) and the ratios off / setting, the fusion rate and the prefix rows run.

For ttf-kqv, per query that is not a keyframe, in normalised action units (what the flow predicts; mean |a| over
the 7 dims of the 50 actions, and the largest |a|):
- vs same tokens: against a plain prefix over the same fused tokens (a copy of its TTF state, every row run):
  what the K/V approximation alone moves;
- vs TTF: against the `libero` policy's chunk (its own TTF state, whose relevance comes from a full prefix);
- vs off, and TTF vs off: the scale token fusion already moves the chunk by.
Random weights: the distances are sensitivities, not task success.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ttf_vla.measure.latency import tail_latency
from ttf_vla.models.pi0 import random_pi0_checkpoint
from ttf_vla.policies import Observation, Pi0Policy

FRAMES = Path(__file__).parent / "data" / "libero_object_t0_frames.npz"
SETTINGS = ("off", "libero", "ttf-kqv")
PHASES = ("vision", "projector", "prefill", "suffix")
INSTRUCTION = "pick up the alphabet soup and place it in the basket"


def wrist_frames(frames: np.ndarray) -> np.ndarray:
    """The hand's view: the scene flipped and shifted further at every query, so every patch changes."""
    return np.stack([np.roll(frame[::-1], shift=5 * t, axis=1) for t, frame in enumerate(frames)])


def proprio_at(step: int) -> np.ndarray:
    """Raw 8-d proprio (eef position, axis-angle, finger joints), moving a little."""
    return np.array([-0.02, 0.0, 1.05, 3.0, -0.1, 0.0, 0.02, -0.02]) + 0.002 * step


def normalised(policy: Pi0Policy, chunk: np.ndarray) -> np.ndarray:
    stats = policy.checkpoint.stats["action"]
    return (chunk - stats["mean"]) / stats["std"]


def gap(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    diff = np.abs(a - b)
    return float(diff.mean()), float(diff.max())


def rotated(settings, i: int) -> list:
    return list(settings[i % len(settings):]) + list(settings[: i % len(settings)])


def bench(size: str, frames: np.ndarray, seed: int) -> dict:
    checkpoint = random_pi0_checkpoint(size, seed)
    policies = {s: Pi0Policy(checkpoint, s) for s in SETTINGS}
    kqv = policies["ttf-kqv"]
    shadow = Pi0Policy(checkpoint, kqv.setting.ttf)  # plain TTF over kqv's fused tokens (its state copied each query)
    wrist = wrist_frames(frames)
    ms = {s: [] for s in SETTINGS}
    fused_ms = {s: [] for s in SETTINGS}  # the queries that are not keyframes (the same ones in every setting: K = 3)
    phase = {s: {p: [] for p in PHASES} for s in SETTINGS}
    totals = {s: [] for s in SETTINGS}
    rows, gaps = [], {"vs_same_tokens": [], "vs_ttf": [], "vs_off": [], "ttf_vs_off": []}
    for i in range(len(frames)):
        seen = Observation({"primary": frames[i], "wrist": wrist[i]}, INSTRUCTION, proprio_at(i))
        chunks = {}
        for s in rotated(SETTINGS, i):
            if s == "ttf-kqv":
                shadow.fusion = copy.deepcopy(kqv.fusion)
            chunks[s] = normalised(policies[s], policies[s].infer(seen))
            last = policies[s].last
            if i:  # the first query is a full one everywhere (and the warm-up)
                ms[s].append(last.ms)
            if i % kqv.setting.ttf.keyframe:
                fused_ms[s].append(last.ms)
            for p in PHASES:
                phase[s][p].append(last.flops_by_phase.get(p, 0))
            totals[s].append(last.flops)
        same = normalised(shadow, shadow.infer(seen))  # untimed; the same noise draw (its i-th)
        if not kqv.last.is_keyframe:
            rows.append(kqv.last.prefill_rows)
            gaps["vs_same_tokens"].append(gap(chunks["ttf-kqv"], same))
            gaps["vs_ttf"].append(gap(chunks["ttf-kqv"], chunks["libero"]))
            gaps["vs_off"].append(gap(chunks["ttf-kqv"], chunks["off"]))
            gaps["ttf_vs_off"].append(gap(chunks["libero"], chunks["off"]))
    mean = lambda values: float(np.mean(values))  # noqa: E731
    base_ms = statistics.median(ms["off"])
    result = {"size": size, "params_M": round(sum(p.numel() for p in checkpoint.model.parameters()) / 1e6, 1),
              "queries": len(frames), "prefix_rows": checkpoint.model.config.prefix_length, "settings": {}}
    for s in SETTINGS:
        fusion = policies[s].fusion
        names = {key: camera for camera, key in policies[s].keys.items()}
        result["settings"][s] = {
            "ms": {**tail_latency(ms[s]), "median": round(statistics.median(ms[s]), 1)},
            "speed_vs_off": round(base_ms / statistics.median(ms[s]), 3),
            "ms_non_keyframe_median": round(statistics.median(fused_ms[s]), 1),
            "speed_vs_off_non_keyframe": round(statistics.median(fused_ms["off"]) / statistics.median(fused_ms[s]), 3),
            "gflops": {p: round(mean(phase[s][p]) / 1e9, 3) for p in PHASES} | {"total": round(mean(totals[s]) / 1e9, 3)},
            "flops_off_over_setting": {"total": round(mean(totals["off"]) / mean(totals[s]), 3),
                                       "prefill": round(mean(phase["off"]["prefill"]) / mean(phase[s]["prefill"]), 3)},
            "fusion_rate": round(policies[s].stats.fusion_rate, 4),
            "fusion_rate_per_camera": {} if fusion is None else
            {names[k]: round(v.fusion_rate, 4) for k, v in fusion.stats_per_camera.items()},
        }
    result["settings"]["ttf-kqv"]["prefill_rows_median"] = statistics.median(rows) if rows else None
    result["chunk_gaps_non_keyframes"] = {
        name: {"queries": len(values), "mean_abs_median": round(statistics.median(v[0] for v in values), 5),
               "mean_abs_p90": round(sorted(v[0] for v in values)[int(0.9 * (len(values) - 1))], 5),
               "max_abs": round(max(v[1] for v in values), 5)} if values else None
        for name, values in gaps.items()}
    return result


def table(r: dict) -> str:
    lines = ["| setting | ms/query median | p90 / p99 | speed vs off | non-keyframe ms median (speed vs off) "
             "| GFLOPs vision / projector / prefill / suffix | GFLOPs/query | FLOPs off/setting (all / prefill) "
             "| fusion rate (primary / wrist) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s, x in r["settings"].items():
        g, cams = x["gflops"], x["fusion_rate_per_camera"]
        per_camera = f" ({cams['primary']:.1%} / {cams['wrist']:.1%})" if cams else ""
        lines.append(f"| {s} | {x['ms']['median']:.0f} | {x['ms']['p90']:.0f} / {x['ms']['p99']:.0f} | "
                     f"{x['speed_vs_off']:.2f}x | {x['ms_non_keyframe_median']:.0f} ({x['speed_vs_off_non_keyframe']:.2f}x) | "
                     f"{g['vision']:.2f} / {g['projector']:.3f} / {g['prefill']:.2f} / "
                     f"{g['suffix']:.2f} | {g['total']:.2f} | {x['flops_off_over_setting']['total']:.2f}x / "
                     f"{x['flops_off_over_setting']['prefill']:.2f}x | {x['fusion_rate']:.1%}{per_camera} |")
    lines += ["", "| chunk distance (non-keyframe queries, normalised units) | mean abs: median | p90 | max abs |",
              "|---|---|---|---|"]
    names = {"vs_same_tokens": "ttf-kqv vs plain prefix, same fused tokens", "vs_ttf": "ttf-kqv vs libero",
             "vs_off": "ttf-kqv vs off", "ttf_vs_off": "libero vs off"}
    for name, g in r["chunk_gaps_non_keyframes"].items():
        if g:
            lines.append(f"| {names[name]} | {g['mean_abs_median']:.4f} | {g['mean_abs_p90']:.4f} | {g['max_abs']:.4f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="mid", help="the random pi0's size: tiny or mid (default)")
    parser.add_argument("--frames", type=int, default=18, help="queries per setting (the first is left out of the times)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args(argv)
    if args.frames < 4:
        parser.error("--frames must be at least 4: K = 3 leaves two non-keyframes in three")
    torch.set_num_threads(args.threads)
    frames = np.load(FRAMES)["frames"]
    if args.frames > len(frames):
        parser.error(f"--frames: the recorded sequence has {len(frames)} frames")
    began = time.perf_counter()
    result = bench(args.size, frames[: args.frames], args.seed)
    result.update(threads=args.threads, total_s=round(time.perf_counter() - began, 1))
    print(table(result))
    print(f"({result['total_s']:.0f} s, {args.threads} thread(s), {result['params_M']}M parameters)", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
