"""LIBERO episodes per hour: an OpenVLA-OFT checkpoint against an OpenVLA one on the same episodes, one run.

    MUJOCO_GL=egl .venv/bin/python benchmarks/oft_episodes.py [--oft OFT_DIR] [--openvla DIR] [--tasks 2,3,5,9] [--trials 5]

Both run at baseline (`off`) on one worker, task by task in turns (OpenVLA's episodes of a task, then OFT's),
so the machine's load meets both alike. Each evaluation writes its own resumable run folder under --out.
Per model, from the episode lines (model load and env build excluded): episodes per hour of one worker
(3600 / mean episode seconds), success, mean steps, policy ms per action and per query, env ms per step.
OFT answers 8 actions per query and so spends less of an episode in the policy; its episodes also end
sooner when it succeeds sooner, which the steps column shows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from ttf_vla.models.defaults import checkpoint_arg
from ttf_vla.evaluation.libero_eval import EvalConfig, evaluate, parse_tasks


def model_row(name: str, lines: list[dict]) -> dict:
    ok = [l for l in lines if l["error"] is None]
    steps = sum(l["steps"] for l in ok)
    queries = sum(l.get("queries", l["steps"]) for l in ok)  # OpenVLA queries once per step
    return {
        "model": name,
        "episodes": len(ok),
        "errors": len(lines) - len(ok),
        "success": sum(l["success"] for l in ok) / len(ok),
        "mean_steps": steps / len(ok),
        "episodes_per_hour": 3600 / statistics.mean(l["episode_s"] for l in ok),
        "policy_ms_per_action": sum(l["policy_ms"] for l in ok) / steps,
        "policy_ms_per_query": sum(l["policy_ms"] for l in ok) / queries,
        "env_ms_per_step": sum(l["env_ms"] for l in ok) / steps,
        "policy_share": sum(l["policy_ms"] for l in ok) / 1000 / sum(l["episode_s"] for l in ok),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--oft", default="oft-object-small", type=checkpoint_arg,
                        help="an OpenVLA-OFT checkpoint folder (default: the embedded oft-object-small)")
    parser.add_argument("--openvla", default="libero-object-small", type=checkpoint_arg,
                        help="an OpenVLA checkpoint folder (default: the embedded libero-object-small)")
    parser.add_argument("--tasks", default="2,3,5,9", help="libero_object tasks both were trained on (default 2,3,5,9)")
    parser.add_argument("--trials", type=int, default=5, help="initial states per task (default 5)")
    parser.add_argument("--max-steps", type=int, default=None, help="cap below the suite's budget, for quick runs")
    parser.add_argument("--out", default="runs/oft-episodes", help="parent of the two run folders (resumable)")
    args = parser.parse_args()
    models = {"openvla": args.openvla, "oft": args.oft}
    start = time.monotonic()
    for task in parse_tasks(args.tasks):
        for name, checkpoint in models.items():
            config = EvalConfig(checkpoint=checkpoint, suites=["libero_object"], settings=["off"],
                                out=str(Path(args.out) / name), trials=args.trials, tasks=[task], workers=1,
                                max_steps=args.max_steps)
            evaluate(config)
    rows = []
    for name in models:
        lines = [json.loads(l) for l in (Path(args.out) / name / "episodes.jsonl").read_text().splitlines() if l.strip()]
        rows.append(model_row(name, [l for l in lines if l["task"] in parse_tasks(args.tasks)]))
    print("| model | episodes | success | mean steps | episodes/h (1 worker) | policy ms/action | policy ms/query | "
          "env ms/step | policy share of an episode |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['model']} | {r['episodes']} | {r['success']:.0%} | {r['mean_steps']:.0f} | {r['episodes_per_hour']:.0f} | "
              f"{r['policy_ms_per_action']:.1f} | {r['policy_ms_per_query']:.1f} | {r['env_ms_per_step']:.1f} | "
              f"{r['policy_share']:.0%} |")
    print(f"\nOFT / OpenVLA episodes per hour: {rows[1]['episodes_per_hour'] / rows[0]['episodes_per_hour']:.2f}x; "
          f"policy ms per action: {rows[1]['policy_ms_per_action'] / rows[0]['policy_ms_per_action']:.2f}x "
          f"({time.monotonic() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
