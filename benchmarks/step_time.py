"""Per-step time of the baseline and TTF on the same weights and frames, measured in one run.

    .venv/bin/python benchmarks/step_time.py [--sizes tiny,mid] [--steps 24] [--threads 1]

Baseline and TTF steps are interleaved frame by frame so that machine noise hits both alike; we report
medians and the ratio TTF / baseline. TTF as the paper defines it saves no compute (every patch is still
encoded): the ratio measures its bookkeeping (pixel detector, one captured attention layer, fusion).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from ttf_vla.quickstart import DEMO_INSTRUCTION, DEMO_UNNORM_KEY, moving_object_frames
from ttf_vla.models.openvla.tiny import random_checkpoint
from ttf_vla.policies import Observation, OpenVLAPolicy


def ttf_spec(checkpoint, spec: str) -> str:
    layers = checkpoint.model.config.text.num_hidden_layers
    # The presets read layer 15 of 32; a shallower decoder reads the layer at the same relative depth.
    return spec if layers > 15 else f"{spec}:layer={round(15 / 32 * layers)}"


def bench(size: str, steps: int, warmup: int, spec: str) -> dict:
    checkpoint = random_checkpoint(size)
    setting = ttf_spec(checkpoint, spec)
    frames = moving_object_frames(steps + warmup)
    baseline, fused = OpenVLAPolicy(checkpoint), OpenVLAPolicy(checkpoint, setting=setting)
    base_ms, ttf_ms, same = [], [], 0
    for i, frame in enumerate(frames):
        order = (baseline, fused) if i % 2 == 0 else (fused, baseline)
        for policy in order:
            policy.infer(Observation({"primary": frame}, DEMO_INSTRUCTION, unnorm_key=DEMO_UNNORM_KEY))
        if i >= warmup:
            base_ms.append(baseline.last.ms)
            ttf_ms.append(fused.last.ms)
            same += baseline.last.token_ids == fused.last.token_ids
    params = sum(p.numel() for p in checkpoint.model.parameters())
    return {
        "size": size,
        "params_M": round(params / 1e6, 1),
        "ttf": setting,
        "steps": steps,
        "baseline_ms": statistics.median(base_ms),
        "ttf_ms": statistics.median(ttf_ms),
        "ratio": statistics.median(ttf_ms) / statistics.median(base_ms),
        "paired_ratio": statistics.median(t / b for t, b in zip(ttf_ms, base_ms)),
        "fusion_rate": fused.stats.fusion_rate,
        "same_actions": same / steps,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="tiny,mid")
    parser.add_argument("--steps", type=int, default=24)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--ttf", default="libero")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    print("| model | params | TTF setting | baseline ms | TTF ms | TTF/baseline (medians) | median paired ratio | fusion rate |")
    print("|---|---|---|---|---|---|---|---|")
    for size in args.sizes.split(","):
        start = time.perf_counter()
        r = bench(size, args.steps, args.warmup, args.ttf)
        rows.append(r)
        print(
            f"| {r['size']} | {r['params_M']}M | {r['ttf']} | {r['baseline_ms']:.1f} | {r['ttf_ms']:.1f} | "
            f"{r['ratio']:.3f} | {r['paired_ratio']:.3f} | {r['fusion_rate']:.1%} |",
            flush=True,
        )
        print(f"  ({time.perf_counter() - start:.0f} s, {args.threads} thread(s))", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
