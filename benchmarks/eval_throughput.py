"""LIBERO harness throughput: episodes per hour with local workers and with --envs, measured in one run.

    .venv/bin/python benchmarks/eval_throughput.py [--checkpoint DIR] [--trials 4] [--max-steps 30] [--runs workers=1,workers=2,envs=4]

Each configuration runs the same paired episodes (libero_object task 0, settings off and libero) into a
fresh folder: `workers=N` N worker processes, each with its own env and model; `envs=N` N simulator
processes and one batched model (`--envs`). The model memory column is copies x the model's weights. Wall time includes worker start-up (model load, env build), as a user sees it. From the
episode lines: env step ms, policy step ms, reset ms, and the harness's own share of the episode time
(everything that is neither policy, env step, reset nor env build: preprocessing, bookkeeping, writing).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from ttf_vla.models.defaults import default_checkpoint
from ttf_vla.evaluation.libero_eval import EvalConfig, evaluate
from ttf_vla.evaluation.vector import VectorExecutor


def measure(checkpoint: str, run: str, trials: int, max_steps: int) -> dict:
    kind, _, count = run.partition("=")
    if kind not in ("workers", "envs") or not count.isdigit():
        raise ValueError(f"--runs: write workers=N or envs=N, got {run!r}")
    n = int(count)
    executor = VectorExecutor(n) if kind == "envs" else None
    with tempfile.TemporaryDirectory() as out:
        config = EvalConfig(checkpoint=checkpoint, suites=["libero_object"], settings=["off,libero"], out=out,
                            trials=trials, tasks=[0], max_steps=max_steps, workers=n if kind == "workers" else 1)
        start = time.perf_counter()
        store = evaluate(config, executor=executor)
        wall = time.perf_counter() - start
    lines = [l for l in store.lines if l["error"] is None]
    steps = sum(l["steps"] for l in lines)
    episode_s = sum(l["episode_s"] for l in lines)
    accounted = sum(l["policy_ms"] + l["env_ms"] + l["reset_ms"] + l["env_build_ms"] for l in lines) / 1000
    return {
        "run": run,
        "model_copies": n if kind == "workers" else 1,
        "episodes": len(store.lines),
        "errors": len(store.lines) - len(lines),
        "wall_s": wall,
        "episodes_per_hour": len(store.lines) / wall * 3600,
        "policy_ms_per_step": {s: statistics.mean(l["policy_ms"] / l["steps"] for l in lines if l["setting"] == s) for s in ("off", "libero")},
        "env_ms_per_step": sum(l["env_ms"] for l in lines) / steps,
        "reset_ms": statistics.median(l["reset_ms"] for l in lines),
        # With --envs an episode also waits for the others' simulators and batches: no share of its own.
        "harness_share": (episode_s - accounted) / episode_s if kind == "workers" else None,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="default: the embedded tiny random model")
    parser.add_argument("--trials", type=int, default=6)
    parser.add_argument("--max-steps", type=int, default=30)
    parser.add_argument("--runs", default="workers=1,workers=2,envs=4")
    args = parser.parse_args()
    checkpoint = args.checkpoint or str(default_checkpoint())
    weights_mb = sum(f.stat().st_size for f in Path(checkpoint).glob("*.safetensors")) / 2**20
    rows = [measure(checkpoint, run, args.trials, args.max_steps) for run in args.runs.split(",")]
    print(f"model weights on disk: {weights_mb:.0f} MB (loaded in fp32: about {2 * weights_mb:.0f} MB for a bf16 file)\n")
    print("| run | model copies | episodes | wall s | episodes/h | speed-up | policy ms/step off / libero | env ms/step | reset ms | harness share |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        p = r["policy_ms_per_step"]
        print(f"| {r['run']} | {r['model_copies']} | {r['episodes']} | {r['wall_s']:.1f} | {r['episodes_per_hour']:.0f} | "
              f"{r['episodes_per_hour'] / rows[0]['episodes_per_hour']:.2f}x | {p['off']:.1f} / {p['libero']:.1f} | "
              f"{r['env_ms_per_step']:.1f} | {r['reset_ms']:.0f} | {'-' if r['harness_share'] is None else format(r['harness_share'], '.1%')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
