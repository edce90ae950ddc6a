"""Many robots, one model: the server's throughput and latency with batching against one forward per query.

    .venv/bin/python benchmarks/server_batching.py [--sizes tiny,mid] [--sessions 1,2,4,8] [--seconds 15] [--json out.json]

For each model size a random checkpoint is served by `ttf-vla serve` in a subprocess twice, settings
interleaved per session count: `--max-batch 1` (one forward per query, in arrival order: the old model lock)
and `--max-batch 8 --batch-window-ms W` (batched). N client threads (one robot session each, each its own
moving-object frames and instruction) send requests back to back for `--seconds`. We report requests/s, p50
and p99 latency, the batched/serial throughput ratio, and the batched p99 against the single-session median.
Goals (issue 20, mid model): >= 2.5x throughput at 4 sessions; p99 under 2x the single-session latency.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

from server_latency import load, start_server
from ttf_vla.measure.latency import tail_latency
from ttf_vla.models.openvla import make_checkpoint
from ttf_vla.models.openvla.tiny import small_config

INSTRUCTIONS = ("pick up the ketchup and place it in the basket", "open the top drawer",
                "put the bowl on the plate", "pick up the alphabet soup and place it in the basket")


def run(url: str, sessions: int, seconds: float) -> dict:
    result = load(url, sessions, seconds, INSTRUCTIONS)
    tail = tail_latency(result.pop("latencies_ms"))
    return {**result, "p50_ms": tail["p50"], "p99_ms": tail["p99"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="tiny,mid")
    parser.add_argument("--sessions", default="1,2,4,8")
    parser.add_argument("--seconds", type=float, default=15.0, help="length of each load run")
    parser.add_argument("--ttf", default="real-robot")
    parser.add_argument("--window-ms", type=float, default=5.0)
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the server")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    counts = [int(n) for n in args.sessions.split(",")]
    modes = {"serial": ("--max-batch", "1"), "batched": ("--max-batch", "8", "--batch-window-ms", str(args.window_ms))}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            checkpoint_dir = make_checkpoint(Path(tmp) / size, size=size, seed=0, max_shard_bytes=1 << 30)
            layers = small_config(size).text.num_hidden_layers  # the presets read layer 15 of 32: same relative depth
            ttf = args.ttf if layers > 15 or args.ttf == "off" else f"{args.ttf}:layer={round(15 / 32 * layers)}"
            servers = {mode: start_server(checkpoint_dir, ttf, args.threads, extra) for mode, extra in modes.items()}
            try:
                rows = {mode: [] for mode in modes}
                for n in counts:  # interleaved: both modes see the same machine load at each count
                    for mode, (_, url) in servers.items():
                        rows[mode].append(run(url, n, args.seconds))
                        print(f"{size} {mode} {n} sessions: {rows[mode][-1]['requests_per_s']:.2f} req/s", file=sys.stderr)
            finally:
                for process, _ in servers.values():
                    process.terminate()
                    process.wait(10)
            results[size] = rows
    print(f"TTF {args.ttf}, server torch threads {args.threads}, batch window {args.window_ms:g} ms, {args.seconds:g} s per run\n")
    for size, rows in results.items():
        single = rows["serial"][0]["p50_ms"]
        print(f"**{size}** (single-session median {single:.0f} ms)\n")
        print("| sessions | serial req/s | batched req/s | ratio | serial p50 / p99 ms | batched p50 / p99 ms | mean batch | batched p99 / single p50 |")
        print("|---|---|---|---|---|---|---|---|")
        for s, b in zip(rows["serial"], rows["batched"]):
            print(f"| {s['sessions']} | {s['requests_per_s']:.2f} | {b['requests_per_s']:.2f} | {b['requests_per_s'] / s['requests_per_s']:.2f}x | "
                  f"{s['p50_ms']:.0f} / {s['p99_ms']:.0f} | {b['p50_ms']:.0f} / {b['p99_ms']:.0f} | {b['mean_batch']:.2f} | {b['p99_ms'] / single:.2f} |")
        print()
    if args.json is not None:
        args.json.write_text(json.dumps({"ttf": args.ttf, "threads": args.threads, "window_ms": args.window_ms, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
