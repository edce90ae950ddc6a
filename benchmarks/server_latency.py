"""What the policy server adds to a policy step (HTTP + json-numpy), and its throughput, measured in one run.

    .venv/bin/python benchmarks/server_latency.py [--steps 40] [--seconds 8] [--ttf real-robot] [--json out.json]

A tiny random checkpoint is written to a temporary folder and served by `ttf-vla serve` in a subprocess (the
robot would be another machine; a separate process keeps the client off the server's GIL), torch with one
thread on both sides. Latency: in-process `policy.act` calls and `PolicyClient.act` round trips alternate
frame by frame on the same frames and TTF setting; we report medians, the difference of the medians, and the
median per-request overhead (round trip minus the server's own policy time, from its X-TTF-Ms header).
Throughput: requests per second with 1 session, and with 4 sessions sending concurrently (4 client threads).
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

from ttf_vla.serving.client import PolicyClient
from ttf_vla.quickstart import DEMO_INSTRUCTION, DEMO_UNNORM_KEY, moving_object_frames
from ttf_vla.models.openvla import load_checkpoint, make_checkpoint
from ttf_vla.policies import Observation, OpenVLAPolicy


def start_server(checkpoint_dir: Path, ttf: str, threads: int, extra: tuple[str, ...] = ()) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    command = [sys.executable, "-m", "ttf_vla.serving.commands", "serve", "--checkpoint", str(checkpoint_dir),
               "--ttf", ttf, "--port", str(port), "--threads", str(threads), "--log-level", "warning", *extra]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 300
    while True:
        try:
            PolicyClient(url, timeout_s=5).health()
            return process, url
        except OSError:
            if process.poll() is not None or time.monotonic() > deadline:
                process.kill()
                raise RuntimeError(f"the server did not start: {' '.join(command)}") from None
            time.sleep(0.2)


def latency(url: str, checkpoint, ttf: str, steps: int, warmup: int) -> dict:
    frames = moving_object_frames(steps + warmup)
    policy, client = OpenVLAPolicy(checkpoint, setting=ttf), PolicyClient(url, session="latency")
    client.reset()
    local_ms, http_ms, overhead_ms = [], [], []
    for i, frame in enumerate(frames):
        calls = ("local", "http") if i % 2 == 0 else ("http", "local")
        for call in calls:
            start = time.perf_counter()
            if call == "local":
                policy.infer(Observation({"primary": frame}, DEMO_INSTRUCTION, unnorm_key=DEMO_UNNORM_KEY))
            else:
                client.act(frame, DEMO_INSTRUCTION, DEMO_UNNORM_KEY)
            ms = (time.perf_counter() - start) * 1e3
            if i >= warmup:
                (local_ms if call == "local" else http_ms).append(ms)
                if call == "http":
                    overhead_ms.append(ms - client.last["policy_ms"])
    return {
        "steps": steps,
        "in_process_ms": statistics.median(local_ms),
        "http_ms": statistics.median(http_ms),
        "added_ms_difference_of_medians": statistics.median(http_ms) - statistics.median(local_ms),
        "added_ms_per_request_median": statistics.median(overhead_ms),
    }


def load(url: str, sessions: int, seconds: float, instructions=(DEMO_INSTRUCTION,)) -> dict:
    """`sessions` robots (client threads, robot k with instruction k mod len, its own frame offset) send
    requests back to back for `seconds`, starting together; every latency and each answer's batch size."""
    frames = moving_object_frames(16)
    latencies: list[list[float]] = [[] for _ in range(sessions)]
    batches: list[int] = []
    start_line = threading.Barrier(sessions)
    stop = time.perf_counter() + seconds + 0.5  # the barrier is passed well within the extra half second

    def robot(k: int) -> None:
        client = PolicyClient(url, session=f"robot-{sessions}-{k}")
        client.reset()
        text = instructions[k % len(instructions)]
        start_line.wait()
        while time.perf_counter() < stop:
            begin = time.perf_counter()
            client.act(frames[(len(latencies[k]) + 3 * k) % len(frames)], text, DEMO_UNNORM_KEY)
            latencies[k].append((time.perf_counter() - begin) * 1e3)
            batches.append(client.last["batch"])

    begin = time.perf_counter()
    workers = [threading.Thread(target=robot, args=(k,)) for k in range(sessions)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    every = [ms for per in latencies for ms in per]
    return {"sessions": sessions, "requests": len(every), "requests_per_s": len(every) / (time.perf_counter() - begin),
            "latencies_ms": every, "mean_batch": sum(batches) / max(1, len(batches))}


def throughput(url: str, sessions: int, seconds: float) -> dict:
    run = load(url, sessions, seconds)
    return {"sessions": sessions, "requests": run["requests"], "requests_per_s": run["requests_per_s"],
            "median_latency_ms": statistics.median(run["latencies_ms"])}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40, help="latency pairs (after the warm-up)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=8.0, help="length of each throughput run")
    parser.add_argument("--ttf", default="real-robot")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, client and server")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint_dir = make_checkpoint(Path(tmp) / "tiny", seed=0)
        checkpoint = load_checkpoint(checkpoint_dir, dtype=torch.float32)
        process, url = start_server(checkpoint_dir, args.ttf, args.threads)
        try:
            lat = latency(url, checkpoint, args.ttf, args.steps, args.warmup)
            rates = [throughput(url, n, args.seconds) for n in (1, 4)]
        finally:
            process.terminate()
            process.wait(10)
    print(f"tiny model, TTF {args.ttf}, torch threads {args.threads}, server in a subprocess on 127.0.0.1\n")
    print("| in-process policy.act ms | HTTP round trip ms | added ms (difference of medians) | added ms (median per request) |")
    print("|---|---|---|---|")
    print(f"| {lat['in_process_ms']:.1f} | {lat['http_ms']:.1f} | {lat['added_ms_difference_of_medians']:.1f} | {lat['added_ms_per_request_median']:.2f} |")
    print("\n| sessions | requests/s | median latency ms |")
    print("|---|---|---|")
    for r in rates:
        print(f"| {r['sessions']} | {r['requests_per_s']:.2f} | {r['median_latency_ms']:.1f} |")
    if args.json is not None:
        args.json.write_text(json.dumps({"ttf": args.ttf, "threads": args.threads, "latency": lat, "throughput": rates}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
