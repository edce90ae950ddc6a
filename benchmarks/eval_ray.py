"""Ray executor against the local one: episodes per hour at 2 workers, Ray's start-up and per-episode cost.

    .venv/bin/python benchmarks/eval_ray.py [--checkpoint DIR] [--trials 4] [--max-steps 30] [--repeats 3]

Throughput: the same paired real-LIBERO episodes (libero_object task 0, settings off and libero) through
`evaluate` into a fresh folder, with the local executor (2 worker processes) and the Ray executor
(2 actors on a local Ray instance), alternating, `--repeats` times each; medians. Wall time includes
start-up (model load, env build), as a user sees it; "steady" counts from the first result on.

Start-up: `ray.init` of a local instance; then the time from the executor's call to its first result,
less that episode's own time (actor processes, model load, warm-up). Per-episode overhead: one worker
runs `--calls` episodes of zero policy steps on a no-op env, back to back; the driver's time per
episode less the episode's own time, for Ray (a task round trip to an actor) and in process.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

from ttf_vla.models.defaults import default_checkpoint
from ttf_vla.evaluation.episode import EpisodeSpec, ModelSource
from ttf_vla.evaluation.libero_eval import EvalConfig, evaluate
from ttf_vla.evaluation.local import run_local
from ttf_vla.evaluation.ray_executor import RayExecutor


class NullEnv:
    instruction, task_name = "pick up the ketchup", "null"

    def __init__(self, suite, task, resolution=256):
        pass

    def reset(self, init_state):
        return None

    def close(self):
        pass


class Timed:
    """Wraps an executor: when it was called and when each result came back."""

    def __init__(self, executor):
        self.executor, self.called, self.returned, self.lines = executor, 0.0, [], []

    def __call__(self, specs, source, workers, on_result, video_dir=None, **kwargs):
        def timed(line):
            self.returned.append(time.perf_counter())
            self.lines.append(line)
            on_result(line)

        self.called = time.perf_counter()
        self.executor(specs, source, workers, timed, video_dir=video_dir, **kwargs)

    def startup_s(self) -> float:
        return self.returned[0] - self.called - self.lines[0]["episode_s"]


def throughput(checkpoint: str, executor, trials: int, max_steps: int) -> dict:
    with tempfile.TemporaryDirectory() as out:
        config = EvalConfig(checkpoint=checkpoint, suites=["libero_object"], settings=["off,libero"], out=out,
                            trials=trials, tasks=[0], max_steps=max_steps, workers=2)
        timed = Timed(executor)
        start = time.perf_counter()
        evaluate(config, executor=timed)
        wall = time.perf_counter() - start
    n = len(timed.lines)
    steady = timed.returned[-1] - timed.returned[0]
    return {
        "episodes_per_hour": n / wall * 3600,
        "steady_per_hour": (n - 1) / steady * 3600 if n > 1 else float("nan"),
        "startup_s": timed.startup_s(),
        "episode_s": statistics.median(line["episode_s"] for line in timed.lines),
        "errors": sum(line["error"] is not None for line in timed.lines),
    }


def overhead_ms(executor, source: ModelSource, calls: int) -> float:
    """Driver time per back-to-back episode less the episode's own time, on one worker."""
    specs = [EpisodeSpec("libero_object", 0, i, "off", 0, "libero_object_no_noops") for i in range(calls)]
    timed = Timed(executor)
    timed(specs, source, 1, lambda line: None, env_factory=NullEnv)
    gaps = [b - a for a, b in zip(timed.returned, timed.returned[1:])]
    own = [line["episode_s"] for line in timed.lines[1:]]
    return statistics.median(g - o for g, o in zip(gaps, own)) * 1000


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="default: the embedded tiny random model")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--calls", type=int, default=30)
    args = parser.parse_args()
    import ray

    checkpoint = args.checkpoint or str(default_checkpoint())
    print(f"load before: {os.getloadavg()[0]:.2f}", file=sys.stderr)
    rows: dict[str, list[dict]] = {"local": [], "ray": []}
    for _ in range(args.repeats):
        rows["local"].append(throughput(checkpoint, run_local, args.trials, args.max_steps))
        rows["ray"].append(throughput(checkpoint, RayExecutor(), args.trials, args.max_steps))  # its own Ray instance

    inits, shutdowns, ray_overhead, local_overhead = [], [], [], []
    source = ModelSource(checkpoint)
    for _ in range(args.repeats):
        executor = RayExecutor()
        start = time.perf_counter()
        executor._connect(ray, workers=1)  # a local instance, as the executor starts one
        inits.append(time.perf_counter() - start)
        try:
            ray_overhead.append(overhead_ms(executor, source, args.calls))
        finally:
            start = time.perf_counter()
            ray.shutdown()
            shutdowns.append(time.perf_counter() - start)
        local_overhead.append(overhead_ms(run_local, source, args.calls))
    print(f"load after: {os.getloadavg()[0]:.2f}", file=sys.stderr)

    def med(name: str, key: str) -> float:
        return statistics.median(r[key] for r in rows[name])

    print(f"{args.trials * 2} episodes of {args.max_steps} steps (libero_object task 0, off + libero), 2 workers, "
          f"medians of {args.repeats}\n")
    print("| executor | episodes/h (wall) | episodes/h (steady) | start-up to first result s | episode s | errors |")
    print("|---|---|---|---|---|---|")
    for name in rows:
        print(f"| {name} | {med(name, 'episodes_per_hour'):.0f} | {med(name, 'steady_per_hour'):.0f} | "
              f"{med(name, 'startup_s'):.1f} | {med(name, 'episode_s'):.2f} | {sum(r['errors'] for r in rows[name])} |")
    print(f"\nRay local instance: ray.init {statistics.median(inits):.1f} s, ray.shutdown {statistics.median(shutdowns):.1f} s")
    print(f"per-episode overhead (back to back, 1 worker): Ray {statistics.median(ray_overhead):.1f} ms, "
          f"in process {statistics.median(local_overhead):.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
