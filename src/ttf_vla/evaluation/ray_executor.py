"""Run episode specs on a Ray cluster (`ttf-vla eval libero --executor ray`).

The same contract as `local.run_local`: results reach the caller one by one, as episodes end, and the
caller alone writes them. Each of the `workers` Ray actors holds one `WorkerContext` (the loaded model,
the current task's env, a policy per TTF setting) for its whole life and runs `run_episode`, one episode
at a time. An actor whose process dies (killed, out of memory, node lost) is replaced and its episode
runs again, a bounded number of times; an exception inside an episode is that episode's error, never
retried. Needs the `ray` extra: pip install 'ttf-vla[ray]'.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterable

from .episode import EpisodeSpec, ModelSource, WorkerContext, run_episode
from .local import MAX_ATTEMPTS, _died
from .workers import first_line

log = logging.getLogger(__name__)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RuntimeError("--executor ray needs Ray: pip install 'ttf-vla[ray]'") from None
    return ray


class EpisodeActor:
    """The body of one Ray actor (wrapped with `ray.remote` when the executor runs)."""

    def __init__(self, source: ModelSource, video_dir: str | None, threads: int, env_factory: Callable | None):
        self.source, self.video_dir, self.threads, self.env_factory = source, video_dir, threads, env_factory
        self.name = f"{socket.gethostname()}:{os.getpid()}"
        self.context: WorkerContext | None = None

    def start(self) -> str:
        """Check the checkpoint on this node (cheap), then load it once for the actor's life."""
        import ray
        import torch

        from ..policies import inspect_any_checkpoint

        try:
            inspect_any_checkpoint(self.source.checkpoint)
        except Exception as error:
            node = f"{socket.gethostname()} ({ray.util.get_node_ip_address()})"
            raise FileNotFoundError(f"checkpoint not readable on Ray node {node}: {error}") from None
        torch.set_num_threads(self.threads)
        os.environ.setdefault("LP_NUM_THREADS", str(self.threads))  # Mesa's renderer: else a thread per core
        self.context = WorkerContext(self.source, env_factory=self.env_factory, video_dir=self.video_dir)
        return self.name

    def run(self, spec: EpisodeSpec) -> dict:
        return {**run_episode(spec, self.context), "worker": self.name}


@dataclass(eq=False)
class _Actor:
    handle: Any
    name: str = "?"
    task: tuple | None = None  # (suite, task) of its last episode: its env is built for that task


class RayExecutor:
    """`evaluate(config, executor=RayExecutor(...))`: called like `run_local`.

    address: `HOST:PORT` or `auto` to join a running cluster; None starts a local Ray instance for the
    run (bound to 127.0.0.1) and stops it afterwards. If Ray is already initialised in this process, the
    executor uses that and leaves it running. An episode whose actor dies is run at most `max_attempts`
    times. The run fails when no actor is ready for `start_timeout_s` (resources that never come).
    """

    def __init__(self, address: str | None = None, cpus_per_worker: float = 1.0, gpus_per_worker: float = 0.0,
                 max_attempts: int = MAX_ATTEMPTS, start_timeout_s: float = 1800.0, poll_s: float = 1.0):
        _import_ray()
        if cpus_per_worker <= 0 or gpus_per_worker < 0 or max_attempts < 1:
            raise ValueError("--cpus-per-worker must be > 0, --gpus-per-worker >= 0, max_attempts >= 1")
        self.address, self.cpus, self.gpus = address, cpus_per_worker, gpus_per_worker
        self.max_attempts, self.start_timeout_s, self.poll_s = max_attempts, start_timeout_s, poll_s
        self.workers = self.alive = self.starting = self.replaced = 0

    def describe(self) -> str:
        """For the progress line: e.g. `actors 2/2 alive` or `actors 1/2 alive, 1 starting, 1 replaced`."""
        text = f"actors {self.alive}/{self.workers} alive"
        if self.starting:
            text += f", {self.starting} starting"
        if self.replaced:
            text += f", {self.replaced} replaced"
        return text

    def __call__(
        self,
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
        if source.device.startswith("cuda") and self.gpus <= 0:
            raise ValueError("--device cuda with --executor ray needs --gpus-per-worker > 0")
        if not specs:
            return
        # Other nodes have other working directories: send an absolute path (symlinks left as they are).
        source = replace(source, checkpoint=os.path.abspath(source.checkpoint))
        video_dir = os.path.abspath(video_dir) if video_dir else None
        ray = _import_ray()
        started = self._connect(ray, workers)
        actor_class = ray.remote(EpisodeActor).options(num_cpus=self.cpus, num_gpus=self.gpus, max_restarts=0, max_task_retries=0)
        args = (source, video_dir, max(1, int(self.cpus)), env_factory)
        actors: list[_Actor] = []
        try:
            self._run(ray, specs, lambda: actor_class.remote(*args), workers, on_result, actors)
        finally:
            for actor in actors:
                _kill(ray, actor.handle)
            self.alive = self.starting = 0
            if started:
                ray.shutdown()

    def _connect(self, ray, workers: int) -> bool:
        """Join the cluster at `address`, or start a local instance; True when this call initialised Ray."""
        if ray.is_initialized():
            return False
        if self.address:
            try:
                ray.init(address=self.address)
            except ConnectionError as error:
                raise RuntimeError(f"no Ray cluster at --ray-address {self.address}: {error}") from None
            return True
        # Ray turns 127.0.0.1 into this machine's outward address unless it thinks clusters are off;
        # a Ray instance for one run on one machine has no other node, so keep it off the network.
        from ray._private import ray_constants

        cluster = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
        ray_constants.ENABLE_RAY_CLUSTER = False
        try:
            cpus = max(os.cpu_count() or 1, math.ceil(workers * self.cpus))  # logical: --workers N always fits
            ray.init(num_cpus=cpus, _node_ip_address="127.0.0.1", include_dashboard=False)
        finally:
            ray_constants.ENABLE_RAY_CLUSTER = cluster
        return True

    def _run(self, ray, specs, new_actor, workers, on_result, actors: list[_Actor]) -> None:
        from ray.exceptions import RayError, RayTaskError

        self.workers, self.replaced = min(workers, len(specs)), 0
        queue = list(specs)
        attempts = {spec: 0 for spec in specs}
        starting: dict = {}  # start() ref -> actor
        running: dict = {}  # run() ref -> (actor, spec)
        idle: list[_Actor] = []
        start_deaths = 0
        last_ready = time.monotonic()

        def launch() -> None:
            actor = _Actor(new_actor())
            actors.append(actor)
            starting[actor.handle.start.remote()] = actor

        def lose(actor: _Actor) -> None:
            actors.remove(actor)
            _kill(ray, actor.handle)  # a no-op for a dead actor; frees a hung one's resources

        while queue or running:
            while len(starting) + len(idle) + len(running) < min(workers, len(queue) + len(running)):
                launch()  # at the start, and in place of an actor that died
            while queue and idle:
                actor = idle.pop(0)
                spec = next((s for s in queue if (s.suite, s.task) == actor.task), queue[0])  # keep its env
                queue.remove(spec)
                actor.task = (spec.suite, spec.task)
                running[actor.handle.run.remote(spec)] = (actor, spec)
            self.alive, self.starting = len(idle) + len(running), len(starting)
            ready, _ = ray.wait([*starting, *running], num_returns=1, timeout=self.poll_s)
            for ref in ready:
                if ref in starting:
                    actor = starting.pop(ref)
                    try:
                        actor.name = ray.get(ref)
                    except RayTaskError as error:  # the checkpoint check or the model load raised: fail early
                        raise RuntimeError(f"a Ray actor failed to start: {first_line(error.cause or error)}") from None
                    except RayError as error:  # its process died while loading (e.g. out of memory)
                        lose(actor)
                        start_deaths += 1
                        log.warning("a Ray actor died while starting: %s", _cause(error))
                        if start_deaths >= workers * self.max_attempts:
                            raise RuntimeError(f"Ray actors died {start_deaths} times while starting; last: {_cause(error)}") from None
                        continue
                    idle.append(actor)
                    last_ready = time.monotonic()
                    continue
                actor, spec = running.pop(ref)
                try:
                    line = ray.get(ref)
                except RayTaskError as error:  # raised outside run_episode's own guard: this episode's error
                    idle.append(actor)
                    line = {**_died(spec, attempts[spec] + 1), "error": first_line(error.cause or error), "traceback": str(error)}
                except RayError as error:  # the actor's process died in the middle of the episode
                    lose(actor)
                    self.replaced += 1
                    attempts[spec] += 1
                    cause = _cause(error)
                    log.warning("Ray actor %s died running %s (attempt %d of %d): %s", actor.name, spec.key, attempts[spec], self.max_attempts, cause)
                    if attempts[spec] < self.max_attempts:
                        queue.insert(0, spec)
                        continue
                    line = _died(spec, attempts[spec])
                    line["error"] += f"; last: {cause}"
                else:
                    idle.append(actor)
                on_result(line)
            self.alive, self.starting = len(idle) + len(running), len(starting)
            if self.alive:
                last_ready = time.monotonic()
            elif time.monotonic() - last_ready > self.start_timeout_s:
                raise RuntimeError(
                    f"no Ray actor ready for {self.start_timeout_s:.0f} s; each asks for {self.cpus} CPU and {self.gpus} GPU, "
                    f"the cluster has {ray.cluster_resources()}"
                )


def _kill(ray, handle) -> None:
    try:
        ray.kill(handle)
    except Exception as error:  # the cluster itself may be gone; the rest must still be stopped
        log.warning("could not kill a Ray actor: %s", error)


def _cause(error: BaseException) -> str:
    """The reason Ray gives for a dead actor, in one line (its messages run over many)."""
    text = " ".join(str(error).split())
    for marker in ("Worker exit detail:", "The actor is dead because", "The node"):
        if marker in text:
            text = text[text.index(marker):]
            break
    return f"{type(error).__name__}: {text}"[:300]
