"""Run episode specs on this machine: in process (1 worker) or in worker processes, each with its own
env and model. Results reach the caller one by one, as episodes end; the caller alone writes them."""

from __future__ import annotations

import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Callable, Iterable

from ..envs.simulator import simulator_stack
from .episode import EpisodeSpec, ModelSource, WorkerContext, run_episode
from ..runs.processes import die_with_parent

MAX_ATTEMPTS = 2  # an episode whose worker process dies is run once more, then recorded as an error

_context: WorkerContext | None = None  # one per worker process


def _init_worker(source: ModelSource, video_dir: str | None, threads: int) -> None:
    die_with_parent()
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
    queue, suspects = list(specs), []
    while queue or suspects:
        # A dead worker breaks the whole pool, so every episode then in flight is a suspect and runs again
        # alone, before anything else; there a death is its own. An episode is given up only after a death
        # of its own, so one crash never condemns the episodes that happened to run beside it.
        alone = bool(suspects)
        batch = [suspects.pop(0)] if alone else queue
        in_flight, unstarted = _run_pool(batch, workers, on_result, (source, video_dir, threads))
        queue = queue if alone else unstarted
        for spec in in_flight:
            attempts[spec] += 1
            if alone and attempts[spec] >= MAX_ATTEMPTS:
                on_result(_died(spec, attempts[spec]))
            else:
                suspects.append(spec)


def _run_pool(specs: list[EpisodeSpec], workers: int, on_result, initargs) -> tuple[list, list]:
    """Run specs on a fresh pool until done or a worker dies; return (in flight, not started) at that point."""
    queue = sorted(specs)
    with ProcessPoolExecutor(
        max_workers=min(workers, len(queue)), mp_context=get_context("spawn"), initializer=_init_worker, initargs=initargs
    ) as pool:
        # One episode per worker in flight, so a dead worker takes only running episodes with it.
        running: dict = {}
        while queue or running:
            while queue and len(running) < workers:
                spec = queue.pop(0)
                running[pool.submit(_run_in_worker, spec)] = spec
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                try:
                    result = future.result()
                except BrokenProcessPool:
                    return sorted(running.values()), queue
                running.pop(future)
                on_result(result)
    return [], []


def _died(spec: EpisodeSpec, attempts: int) -> dict:
    return {
        **spec.to_dict(),
        "simulator": simulator_stack(),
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
