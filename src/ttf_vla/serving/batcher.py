"""One model, many robots: policy queries of different sessions that arrive close together run as one forward.

A single worker thread owns the model. It takes the first waiting query, waits up to `window_ms` for more
(at most `max_batch` in all), and runs them with `policies.infer_batch`; each session's TTF state stays its own.
The wait is skipped while a single session is active (no other one asked within the last second, or three
forwards if those are longer), so a lone robot pays no window.
Queries batch with queries of policies of their own family and model. Queries whose policy says it cannot
batch (ttf-kqv, VLA-Cache: one decoder cache per stream) run alone, one after another, as they did under
the old model lock. Each session has
at most one query in flight (the server holds the session's lock around it), so a session's queries keep
their order.

Isolation: a batch that fails runs each of its queries alone, so only the query that fails fails. (A
failure before the forward, such as a bad image, changes no TTF state; one inside it restarts the batch's
TTF states, whose next step is then a keyframe.)
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..policies import Observation, Policy, infer_batch

log = logging.getLogger("ttf_vla.serving")

ACTIVE_S = 1.0  # a session that asked this recently (or within 3 forwards) may ask again soon: worth waiting for


@dataclass
class Query:
    policy: Any  # any family's policy (policies.base)
    observation: Observation
    done: Future = field(default_factory=Future)

    @property
    def group(self) -> tuple:
        """Queries that can share a forward: policies of one family on one loaded model."""
        return type(self.policy), id(self.policy.model)

    def run_alone(self) -> np.ndarray:
        return self.policy.infer(self.observation)


@dataclass
class BatchStats:
    forwards: int = 0  # model calls (a batch, or a query run alone)
    queries: int = 0
    largest: int = 0
    fallbacks: int = 0  # batches that failed and ran their queries alone

    def to_dict(self) -> dict:
        mean = self.queries / self.forwards if self.forwards else 0.0
        return {"forwards": self.forwards, "queries": self.queries, "mean_batch": round(mean, 3),
                "largest_batch": self.largest, "fallbacks": self.fallbacks}


class Batcher:
    def __init__(self, max_batch: int = 8, window_ms: float = 5.0):
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ValueError(f"max_batch must be an int >= 1, got {max_batch!r}")
        if not 0 <= window_ms <= 1000:
            raise ValueError(f"window_ms must be in 0..1000 (milliseconds), got {window_ms!r}")
        self.max_batch, self.window_s = max_batch, window_ms / 1000.0
        self.stats = BatchStats()
        self._last_seen: dict[int, float] = {}  # id(policy) -> when it last asked (worker thread only)
        self._forward_s = 0.0  # how long the last forward took
        self._queue: queue.Queue[Query | None] = queue.Queue()
        self._thread = threading.Thread(target=self._serve, name="ttf-vla-batcher", daemon=True)
        self._thread.start()

    def infer(self, policy: Policy, observation: Observation) -> tuple[np.ndarray, int]:
        """The chunk of one query (blocks until its batch has run) and the size of the batch that computed it."""
        query = Query(policy, observation)
        self._queue.put(query)
        return query.done.result()

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=10)

    # ----------------------------------------------------------------- the worker
    def _serve(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch = [first]
            now = time.monotonic()
            self._last_seen[id(first.policy)] = now
            horizon = max(ACTIVE_S, 3 * self._forward_s)
            others = any(now - seen < horizon for key, seen in self._last_seen.items() if key != id(first.policy))
            deadline = now + (self.window_s if others else 0.0)
            while len(batch) < self.max_batch and first.policy.batchable:
                try:
                    query = self._queue.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if query is None:
                    self._queue.put(None)  # stop after this batch
                    break
                batch.append(query)
                self._last_seen[id(query.policy)] = time.monotonic()
            if len(self._last_seen) > 4 * self.max_batch + 64:  # forget sessions long gone
                self._last_seen = {k: t for k, t in self._last_seen.items() if now - t < horizon}
            began = time.monotonic()
            self._run(batch)
            self._forward_s = time.monotonic() - began

    def _run(self, batch: list[Query]) -> None:
        alone = [q for q in batch if not q.policy.batchable]
        groups: dict[tuple, list[Query]] = {}
        for query in batch:
            if query.policy.batchable:
                groups.setdefault(query.group, []).append(query)
        for together in groups.values():
            if len(together) < 2:
                alone += together
                continue
            try:
                answers = infer_batch([q.policy for q in together], [q.observation for q in together])
            except Exception:
                log.exception("a batch of %d failed; running its queries alone", len(together))
                self.stats.fallbacks += 1
                alone += together
            else:
                self._count(len(together))
                for query, answer in zip(together, answers):
                    query.done.set_result((answer, len(together)))
        for query in alone:
            self._count(1)
            try:
                query.done.set_result((query.run_alone(), 1))
            except Exception as error:
                query.done.set_exception(error)

    def _count(self, size: int) -> None:
        self.stats.forwards += 1
        self.stats.queries += size
        self.stats.largest = max(self.stats.largest, size)
