"""OpenVLA-OFT against OpenVLA on the same weights and frames: policy ms per query and per action, and TTF's
overhead on OFT, measured in one run.

    .venv/bin/python benchmarks/oft_step.py [--sizes tiny,mid] [--queries 12] [--threads 1]

The settings take turns query by query (the order rotates), so machine noise hits them alike; medians. OFT
answers 8 actions per query (one forward, parallel decoding); OpenVLA one action per step (a prefill, then 7
greedy tokens). The wrist camera's frames move everywhere (the hand moves), the third-person ones only where
the block slides, so the two cameras' fusion rates differ as on a robot.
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

from ttf_vla.quickstart import DEMO_INSTRUCTION, DEMO_UNNORM_KEY, moving_object_frames
from ttf_vla.models.openvla.tiny import random_checkpoint
from ttf_vla.models.oft import random_oft_checkpoint
from ttf_vla.policies import Observation, OFTPolicy, OpenVLAPolicy

OFT_SETTINGS = ("off", "libero", "libero:topk_scope=joint")


def wrist_frames(frames: np.ndarray) -> np.ndarray:
    """The hand's view: the scene shifted a little more at every step (every patch changes)."""
    return np.stack([np.roll(frame[::-1], shift=5 * t, axis=1) for t, frame in enumerate(frames)])


def with_layer(label: str, layer: str) -> str:
    if label == "off" or not layer:
        return label
    return f"{label}{',' if ':' in label else ':'}attention_layer={layer}"


def bench(size: str, queries: int, warmup: int) -> dict:
    seed = 0
    openvla, oft = random_checkpoint(size, seed), random_oft_checkpoint(size, seed)  # the same VLA weights
    frames = moving_object_frames(queries + warmup)
    wrist = wrist_frames(frames)
    proprio = np.zeros(8)
    layers = oft.model.config.vla.text.num_hidden_layers
    # The presets read layer 15 of 32; a shallower decoder reads the layer at the same relative depth.
    layer = "" if layers > 15 else f"{round(15 / 32 * layers)}"
    policies = {"openvla off": OpenVLAPolicy(openvla)}
    policies.update({f"oft {s}": OFTPolicy(oft, setting=with_layer(s, layer)) for s in OFT_SETTINGS})
    ms: dict[str, list[float]] = {name: [] for name in policies}
    names = list(policies)
    for i in range(queries + warmup):
        for name in names[i % len(names):] + names[: i % len(names)]:
            policy = policies[name]
            if isinstance(policy, OFTPolicy):
                policy.infer(Observation({"primary": frames[i], "wrist": wrist[i]}, DEMO_INSTRUCTION, proprio, DEMO_UNNORM_KEY))
            else:
                policy.infer(Observation({"primary": frames[i]}, DEMO_INSTRUCTION, unnorm_key=DEMO_UNNORM_KEY))
            if i >= warmup:
                ms[name].append(policy.last.ms)
    median = {name: statistics.median(values) for name, values in ms.items()}
    chunk = oft.model.config.chunk
    base = median["oft off"]
    return {
        "size": size,
        "params_M": round(sum(p.numel() for p in oft.model.parameters()) / 1e6, 1),
        "queries": queries,
        "openvla_ms_per_action": median["openvla off"],
        "oft_ms_per_query": {s: median[f"oft {s}"] for s in OFT_SETTINGS},
        "oft_ms_per_action": {s: median[f"oft {s}"] / chunk for s in OFT_SETTINGS},
        "action_throughput_oft_vs_openvla": median["openvla off"] / (base / chunk),
        "ttf_overhead": {s: median[f"oft {s}"] / base for s in OFT_SETTINGS if s != "off"},
        "fusion_rate_per_camera": {s: {c: round(v.fusion_rate, 4) for c, v in policies[f"oft {s}"].fusion.stats_per_camera.items()}
                                   for s in OFT_SETTINGS if s != "off"},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="tiny,mid")
    parser.add_argument("--queries", type=int, default=12)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    print("| model | params | OpenVLA ms/action | OFT ms/query | OFT ms/action | OFT actions/s vs OpenVLA | "
          "TTF (libero) / off | joint top-k / off | fusion primary / wrist (libero) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes.split(","):
        start = time.perf_counter()
        r = bench(size, args.queries, args.warmup)
        rows.append(r)
        rates = r["fusion_rate_per_camera"]["libero"]
        print(f"| {r['size']} | {r['params_M']}M | {r['openvla_ms_per_action']:.1f} | {r['oft_ms_per_query']['off']:.1f} | "
              f"{r['oft_ms_per_action']['off']:.1f} | {r['action_throughput_oft_vs_openvla']:.2f}x | "
              f"{r['ttf_overhead']['libero']:.3f} | {r['ttf_overhead']['libero:topk_scope=joint']:.3f} | "
              f"{rates['primary']:.1%} / {rates['wrist']:.1%} |", flush=True)
        print(f"  ({time.perf_counter() - start:.0f} s, {args.threads} thread(s))", file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
