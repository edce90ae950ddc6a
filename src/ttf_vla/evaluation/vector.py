"""`eval libero --envs N`: N simulator processes feed one batched policy in this process.

With `--workers N` every worker holds its own copy of the model (15 GB each for the 7B model) and the model
idles while its simulator steps. Here the simulators run in N processes that hold no model; this process
holds one, gathers the observations of every episode waiting for an action, and answers them with one
batched forward (`policies.infer_batch`; each episode its own policy and TTF state). Settings that cannot
batch (ttf-kqv, VLA-Cache) answer their episodes one by one. An episode whose policy executes a chunk
(OpenVLA-OFT) is queried when its chunk runs out; the steps in between take the chunk's next action at once.
An in-process queue and pipes rather than the HTTP server: no serialisation to JSON, no network stack, and
the evaluation stays one command.

Episode lines are those of the local executor: the same fields, paired design and action digests (the
batched forward gives each stream its own tokens; tested). OFT's actions are continuous, and a batched chunk
equals the lone one within float tolerance, not bit for bit: batched OFT lines differ in their digests. Two differences, stated in the line: `worker` is
the simulator process, and a policy step's time (`policy_step_ms`) is the time of the batch that answered it.
A simulator process that dies costs no episode: it is restarted and its episode runs again from its reset
(twice at most, then the episode is recorded as an error, as the local executor does).
"""

from __future__ import annotations

import hashlib
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from multiprocessing.connection import wait
from typing import Any, Callable, Iterable

import numpy as np

from ..envs.simulator import simulator_stack
from ..policies import Observation, infer_batch, policy_for
from .episode import EpisodeSpec, ModelSource, WorkerContext, _save_video, episode_fields
from .local import MAX_ATTEMPTS, _died
from .simulators import Simulator
from .workers import first_line


# ---------------------------------------------------------------------------------------------- episodes


@dataclass
class Episode:
    """An episode in flight: its spec, its policy, and what its line will say."""

    spec: EpisodeSpec
    policy: Any
    attempts: int = 0
    result: dict = field(default_factory=dict)
    images: dict | None = None  # the observation waiting for an action: each camera's image, at a query
    proprio: np.ndarray | None = None
    waiting: bool = False  # an observation arrived, the episode waits for its action
    chunk: list = field(default_factory=list)  # the actions of the last chunk not yet executed
    sent: int = 0  # actions sent to the simulator
    instruction: str = ""
    step_ms: list[float] = field(default_factory=list)
    env_ms: float = 0.0
    frames: list = field(default_factory=list)
    digest: Any = field(default_factory=hashlib.sha256)  # every action in order: equal digests, equal actions
    start: float = field(default_factory=time.perf_counter)


class VectorExecutor:
    """`executor(specs, source, workers, on_result, video_dir=...)` for `evaluate`: `envs` simulator
    processes, one model in this process."""

    def __init__(self, envs: int, max_attempts: int = MAX_ATTEMPTS):
        if isinstance(envs, bool) or not isinstance(envs, int) or envs < 1:
            raise ValueError(f"--envs must be an int >= 1, got {envs!r}")
        self.envs, self.max_attempts = envs, max_attempts
        self.batches: list[int] = []  # the size of every forward

    def describe(self) -> str:
        mean = sum(self.batches) / len(self.batches) if self.batches else 0.0
        return f"{self.envs} envs, mean batch {mean:.1f}"

    def __call__(self, specs: Iterable[EpisodeSpec], source: ModelSource, workers: int, on_result: Callable[[dict], None],
                 video_dir: str | None = None, env_factory: Callable | None = None) -> None:
        if workers != 1:
            raise ValueError("--envs runs one model in this process: leave --workers at 1")
        self._queue = sorted(specs)
        if not self._queue:
            return
        context = WorkerContext(source, env_factory=_no_env)  # loaded and warmed up once
        checkpoint, probe = context.checkpoint, context.probe  # probe: what the simulators render, what it reads
        self._on_result, self._video_dir = on_result, video_dir
        self._running: dict[int, Episode] = {}
        self._policies: dict[tuple[int, str], Any] = {}  # one per simulator and setting, reset per episode
        self._new_policy = lambda setting: policy_for(checkpoint, setting=setting, keep_history=video_dir is not None)
        self._cameras, self._proprio = probe.cameras, bool(probe.proprio_dim)
        self._chunked = probe.execute > 1  # its episodes query when a chunk runs out, not at every step
        self._simulators = [Simulator(env_factory) for _ in range(min(self.envs, len(self._queue)))]
        try:
            for slot in range(len(self._simulators)):
                self._next(slot)
            while self._running:
                self._receive()
                ready = [slot for slot, e in self._running.items() if e.waiting]
                if ready:
                    self._act(ready)
        finally:
            for simulator in self._simulators:
                simulator.close()

    def _next(self, slot: int) -> None:
        """Start the next planned episode on this simulator, if any is left."""
        if self._queue:
            spec = self._queue.pop(0)
            key = (slot, spec.setting)
            if key not in self._policies:
                self._policies[key] = self._new_policy(spec.setting)
            self._start(slot, Episode(spec, self._policies[key]))

    def _start(self, slot: int, episode: Episode) -> None:
        episode.policy.reset()
        self._running[slot] = episode
        self._simulators[slot].conn.send(("reset", asdict(episode.spec), self._cameras, self._proprio))  # plain data: no torch there

    def _finish(self, slot: int) -> None:
        episode = self._running.pop(slot)
        self._on_result(self._line(episode, self._simulators[slot].process.pid))
        self._next(slot)

    def _receive(self) -> None:
        """Wait for the simulators that owe an observation; record the episodes that ended."""
        waiting = {self._simulators[slot].conn: slot for slot, e in self._running.items() if not e.waiting}
        for conn in wait(list(waiting)) if waiting else []:
            slot = waiting[conn]
            episode = self._running[slot]
            try:
                kind, first, second = conn.recv()
            except (EOFError, OSError):  # the simulator died: restart it and run its episode again
                self._simulators[slot].restart()
                attempts = episode.attempts + 1
                if attempts >= self.max_attempts:
                    del self._running[slot]
                    self._on_result({**_died(episode.spec, attempts), "worker": self._simulators[slot].process.pid})
                    self._next(slot)
                else:
                    self._start(slot, Episode(episode.spec, episode.policy, attempts=attempts))
                continue
            if kind == "obs":
                if isinstance(second, dict):  # the first observation, after the reset
                    episode.result.update({"env_build_ms": 0.0, **second})
                    episode.instruction = second["instruction"]
                else:
                    episode.env_ms += second
                (episode.images, episode.proprio), episode.waiting = first, True
                if self._video_dir is not None and not episode.chunk:  # one frame per query, as local
                    episode.frames.append(episode.images)
                continue
            if kind == "done":
                episode.result["success"], episode.env_ms = bool(first), episode.env_ms + second
            else:  # "error": the env raised; recorded, reported, counted apart from failures
                episode.result.update(error=first, traceback=second)
            self._finish(slot)

    def _act(self, ready: list[int]) -> None:
        """Answer every waiting episode: batchable policies reading the same attention layer together. An
        episode with actions of its chunk left takes the next one without a query."""
        groups: dict[Any, list[int]] = {}
        for slot in list(ready):
            episode = self._running[slot]
            if episode.chunk:
                self._send(slot, episode, episode.chunk.pop(0))
                ready.remove(slot)
        # Chunked episodes answer most steps from their chunk at once, so their queries drift apart: a query waits
        # for the episodes whose next observation also asks one (their chunks spent), then they batch.
        if self._chunked and any(not e.waiting and not e.chunk for e in self._running.values()):
            return
        for slot in ready:
            episode = self._running[slot]
            policy, fusion = episode.policy, episode.policy.fusion
            layer = fusion.config.attention_layer if fusion is not None and fusion.needs_attention else None
            groups.setdefault(("batch", layer) if policy.batchable else ("alone", slot), []).append(slot)
        for key, slots in groups.items():
            episodes = [self._running[slot] for slot in slots]
            answers: list = []
            if key[0] == "batch" and len(slots) > 1:
                start = time.perf_counter()
                try:
                    answers = self._batch(episodes)
                except Exception:
                    answers = []  # run them alone: only the one that fails fails
                else:
                    ms = (time.perf_counter() - start) * 1000
                    self.batches.append(len(slots))
                    for episode in episodes:
                        episode.step_ms.append(ms)
            if not answers:
                for episode in episodes:
                    start = time.perf_counter()
                    try:
                        answers.append(self._alone(episode))
                    except Exception as error:
                        answers.append(error)
                    self.batches.append(1)
                    episode.step_ms.append((time.perf_counter() - start) * 1000)
            for slot, episode, answer in zip(slots, episodes, answers):
                if isinstance(answer, Exception):  # the policy failed: the episode ends with its error
                    episode.waiting = False
                    episode.result.update(error=first_line(answer), traceback="".join(traceback.format_exception(answer)))
                    episode.step_ms.pop()
                    self._finish(slot)  # the simulator takes the next episode's reset
                    continue
                episode.chunk = list(answer[:episode.policy.execute])
                self._send(slot, episode, episode.chunk.pop(0))

    @staticmethod
    def _observation(episode: Episode) -> Observation:
        return Observation(episode.images, episode.instruction, episode.proprio, episode.spec.unnorm_key)

    def _batch(self, episodes: list[Episode]) -> list:
        return infer_batch([e.policy for e in episodes], [self._observation(e) for e in episodes])

    def _alone(self, episode: Episode):
        return episode.policy.infer(self._observation(episode))

    def _send(self, slot: int, episode: Episode, action) -> None:
        """One action to the simulator, saying whether the next observation is a query's."""
        episode.waiting = False
        episode.digest.update(np.asarray(action, dtype=np.float64).tobytes())
        episode.sent += 1
        self._simulators[slot].conn.send(("step", action, not episode.chunk))

    def _line(self, episode: Episode, pid: int) -> dict:
        steps = episode.sent  # the actions sent to the simulator (OpenVLA: one per query)
        result = {**episode.spec.to_dict(), "success": False, "steps": steps, "error": None, "simulator": simulator_stack()}
        result.update(episode.result)
        result.update(episode_fields(episode.policy, episode.digest, episode.step_ms, episode.env_ms,
                                     time.perf_counter() - episode.start))
        result["worker"] = pid
        if self._video_dir is not None and episode.frames and result["error"] is None:
            result["video"] = str(_save_video(Path(self._video_dir), episode.spec, episode.frames, episode.policy))
        return result


def _no_env(*args, **kwargs):
    raise RuntimeError("the model process of --envs builds no env")
