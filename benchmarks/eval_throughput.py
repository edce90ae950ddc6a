"""LIBERO harness throughput: episodes per hour with 1 and 2 local workers, measured in one run.

    .venv/bin/python benchmarks/eval_throughput.py [--checkpoint DIR] [--trials 4] [--max-steps 30]

Each configuration runs the same paired episodes (libero_object task 0, settings off and libero) into a
fresh folder. Wall time includes worker start-up (model load, env build), as a user sees it. From the
episode lines: env step ms, policy step ms, reset ms, and the harness's own share of the episode time
(everything that is neither policy, env step, reset nor env build: preprocessing, bookkeeping, writing).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time

from ttf_vla.defaults import default_checkpoint
from ttf_vla.evaluation.libero_eval import EvalConfig, evaluate


def measure(checkpoint: str, workers: int, trials: int, max_steps: int) -> dict:
    with tempfile.TemporaryDirectory() as out:
        config = EvalConfig(checkpoint=checkpoint, suites=["libero_object"], settings=["off,libero"], out=out,
                            trials=trials, tasks=[0], max_steps=max_steps, workers=workers)
        start = time.perf_counter()
        store = evaluate(config)
        wall = time.perf_counter() - start
    lines = [l for l in store.lines if l["error"] is None]
    steps = sum(l["steps"] for l in lines)
    episode_s = sum(l["episode_s"] for l in lines)
    accounted = sum(l["policy_ms"] + l["env_ms"] + l["reset_ms"] + l["env_build_ms"] for l in lines) / 1000
    return {
        "workers": workers,
        "episodes": len(store.lines),
        "errors": len(store.lines) - len(lines),
        "wall_s": wall,
        "episodes_per_hour": len(store.lines) / wall * 3600,
        "policy_ms_per_step": {s: statistics.mean(l["policy_ms"] / l["steps"] for l in lines if l["setting"] == s) for s in ("off", "libero")},
        "env_ms_per_step": sum(l["env_ms"] for l in lines) / steps,
        "reset_ms": statistics.median(l["reset_ms"] for l in lines),
        "harness_share": (episode_s - accounted) / episode_s,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="default: the embedded tiny random model")
    parser.add_argument("--trials", type=int, default=6)
    parser.add_argument("--max-steps", type=int, default=30)
    parser.add_argument("--workers", default="1,2")
    args = parser.parse_args()
    checkpoint = args.checkpoint or str(default_checkpoint())
    rows = [measure(checkpoint, int(w), args.trials, args.max_steps) for w in args.workers.split(",")]
    print("| workers | episodes | wall s | episodes/h | speed-up | policy ms/step off / libero | env ms/step | reset ms | harness share |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        p = r["policy_ms_per_step"]
        print(f"| {r['workers']} | {r['episodes']} | {r['wall_s']:.1f} | {r['episodes_per_hour']:.0f} | "
              f"{r['episodes_per_hour'] / rows[0]['episodes_per_hour']:.2f}x | {p['off']:.1f} / {p['libero']:.1f} | "
              f"{r['env_ms_per_step']:.1f} | {r['reset_ms']:.0f} | {r['harness_share']:.1%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
