"""Run episode specs on this machine: in process (1 worker) or in worker processes, each with its own
env and model. Results reach the caller one by one, as episodes end; the caller alone writes them."""

from __future__ import annotations

import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Callable, Iterable

from .episode import EpisodeSpec, ModelSource, WorkerContext, run_episode

MAX_ATTEMPTS = 2  # an episode whose worker process dies is run once more, then recorded as an error

_context: WorkerContext | None = None  # one per worker process


def _init_worker(source: ModelSource, video_dir: str | None, threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    # Mesa's software renderer (behind MUJOCO_GL=egl without a GPU) starts a thread per core in every
    # process; workers sharing the cores would then fight over them.
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    global _context
    _context = WorkerContext(source, video_dir=video_dir)


def _run_in_worker(spec: EpisodeSpec) -> dict:
    result = run_episode(spec, _context)
    result["worker"] = os.getpid()
    return result


def run_local(
    specs: Iterable[EpisodeSpec],
    source: ModelSource,
    workers: int,
    on_result: Callable[[dict], None],
    video_dir: str | None = None,
    env_factory: Callable | None = None,
) -> None:
    specs = list(specs)
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if workers == 1:
        context = WorkerContext(source, env_factory=env_factory, video_dir=video_dir)
        try:
            for spec in specs:
                on_result({**run_episode(spec, context), "worker": os.getpid()})
        finally:
            context.close()
        return
    if env_factory is not None:
        raise ValueError("a custom env_factory is only supported with workers=1")
    threads = max(1, (os.cpu_count() or 1) // workers)
    attempts = {spec: 0 for spec in specs}
    queue = list(specs)

    def retry_or_fail(spec: EpisodeSpec) -> None:
        # Its worker died (killed, out of memory): run it again in a fresh pool, a bounded number of times.
        attempts[spec] += 1
        if attempts[spec] >= MAX_ATTEMPTS:
            on_result(_died(spec, attempts[spec]))
        else:
            queue.append(spec)
    while queue:
        with ProcessPoolExecutor(
            max_workers=min(workers, len(queue)),
            mp_context=get_context("spawn"),
            initializer=_init_worker,
            initargs=(source, video_dir, threads),
        ) as pool:
            # At most one episode per worker in flight, so a dead worker takes only running episodes with it.
            running: dict = {}
            broken = False
            while (queue or running) and not broken:
                while queue and len(running) < workers:
                    spec = queue.pop(0)
                    running[pool.submit(_run_in_worker, spec)] = spec
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in finished:
                    spec = running.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        broken = True
                        retry_or_fail(spec)
                    else:
                        on_result(result)
            for spec in running.values():  # still in flight when the pool broke
                retry_or_fail(spec)
            queue.sort()


def _died(spec: EpisodeSpec, attempts: int) -> dict:
    return {
        **spec.to_dict(),
        "success": False,
        "steps": 0,
        "error": f"WorkerDied: the worker process died {attempts} times while running this episode",
        "fusion_rate": 0.0,
        "reused_slots": 0,
        "total_slots": 0,
        "policy_ms": 0.0,
        "env_ms": 0.0,
        "episode_s": 0.0,
        "ttf": None,
    }
