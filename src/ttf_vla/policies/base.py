"""The one policy interface every model family implements (openpi's shape: `infer`, `reset`).

An `Observation` holds one image per camera the policy names, the instruction, and the proprio where the
policy reads one; `infer` answers a chunk of actions, [chunk_size, action_dim] in dataset units (OpenVLA: a
chunk of one). What differs between families is declared, not tested for by callers:

    cameras        the images `infer` needs, in order ("primary", then e.g. "wrist")
    proprio_dim    the length of the proprio it reads (0: none)
    chunk_size     actions per answer
    action_dim     the length of each action (what a server tells its clients)
    execute        how many of them a closed loop executes before the next query (LIBERO's protocols)
    slots_per_query  visual-token slots one query fills (the baseline's count, for fusion rates)
    batchable      whether its next query can join `infer_batch` with others of its model

Every policy keeps `last` (a `QueryRecord` of its last query: `step`, `is_keyframe`, `actions`, `reused`,
`recompute`, `ms`, `flops`, `batch`), `stats` (fusion statistics), `episode_flops`, `setting`, and
`ttf_disabled()` (a per-call switch-off). `infer_batch` answers several policies of one model in one forward.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Iterator, Mapping, Protocol, Sequence

import numpy as np
import torch

from ..fusion import FusionStats


@dataclass(frozen=True)
class Observation:
    """What a policy sees at one query: camera name -> [H, W, 3] uint8 image, the instruction, the proprio."""

    images: Mapping[str, np.ndarray]
    instruction: str
    proprio: np.ndarray | None = None
    unnorm_key: str | None = None


@dataclass
class QueryRecord:
    """What one query of one episode stream did, every family's: its answer, TTF's decision per token group
    (per camera.tower where a family has several cameras), the decoder reuse, the FLOPs and the time."""

    step: int  # the query's index in the episode (not the action's: a query answers `len(actions)` actions)
    is_keyframe: bool
    actions: np.ndarray  # [chunk, action_dim] in dataset units
    reused: dict[str, int]  # per token group: tokens kept from the last query
    recompute: dict[str, list[int]]  # per token group: the fresh patches
    ms: float  # the query's time on the device's clock (`batch` > 1: the batch's)
    flops: int = 0  # measured: every matmul this query executed (its share of a batch's; ttf_vla.measure.flops)
    flops_by_phase: dict[str, int] = field(default_factory=dict)
    phase_ms: dict[str, float] = field(default_factory=dict)
    batch: int = 1  # streams in the forward that answered this query
    kv_reused: list[int] = field(default_factory=list)  # decoder positions whose K/V came from an earlier query
    prefill_rows: int = 0  # rows that entered the decoder's first layer
    token_ids: list[int] | None = None  # the generated action tokens (families that decode tokens)
    first_logits: torch.Tensor | None = field(default=None, repr=False)  # the logits that chose the first one

    @property
    def action(self) -> np.ndarray:
        """The first action of the chunk (the only one for OpenVLA)."""
        return np.asarray(self.actions)[0]

    def to_json(self) -> dict:
        answer = ({"action": [float(a) for a in self.action]} if len(self.actions) == 1 else
                  {"chunk": [[float(a) for a in action] for action in self.actions]})
        return {
            "step": self.step,
            "keyframe": self.is_keyframe,
            **answer,
            "reused": dict(self.reused),
            "recompute": {group: list(patches) for group, patches in self.recompute.items()},
            "ms": round(self.ms, 3),
            "flops": self.flops,
        }


class Policy(Protocol):
    cameras: tuple[str, ...]
    proprio_dim: int
    chunk_size: int
    action_dim: int
    execute: int
    slots_per_query: int

    def infer(self, observation: Observation) -> np.ndarray: ...

    def reset(self) -> None: ...

    @property
    def batchable(self) -> bool: ...


def check_observation(policy, observation: Observation) -> None:
    """A clear error when an observation lacks what the policy declared it reads."""
    missing = [camera for camera in policy.cameras if observation.images.get(camera) is None]
    if missing:
        raise ValueError(f"this policy reads the cameras {', '.join(policy.cameras)}; the observation has no "
                         f"{', '.join(missing)} image")
    if policy.proprio_dim and observation.proprio is None:
        raise ValueError(f"this policy reads a {policy.proprio_dim}-d proprio; the observation has none")


def infer_batch(policies: Sequence, observations: Sequence[Observation]) -> list[np.ndarray]:
    """One query of each policy (each its own episode stream and TTF state), their shared model run once; each
    answer equals the policy's own `infer` (within float tolerance) and its record has the batch's time."""
    if not policies or len(policies) != len(observations):
        raise ValueError(f"infer_batch needs one observation per policy: got {len(policies)} policies, {len(observations)}")
    family = type(policies[0])
    if any(type(p) is not family for p in policies):
        raise ValueError("policies batched together must be of one family (they share one loaded model)")
    return family.infer_batch(list(policies), list(observations))


class SwitchableTTF:
    """`with policy.ttf_disabled():` runs the plain model for the calls inside, a free A/B in one run (PEFT's
    `disable_adapter`); the policy's TTF (and reuse) state is left untouched by those calls."""

    _ttf_enabled = True

    @contextlib.contextmanager
    def ttf_disabled(self) -> Iterator[None]:
        previous, self._ttf_enabled = self._ttf_enabled, False
        try:
            yield
        finally:
            self._ttf_enabled = previous


class EpisodePolicy(SwitchableTTF):
    """What every family's policy keeps per episode: its query count, FLOPs, last record and TTF state."""

    fusion = None
    step = 0
    episode_flops = 0  # every query's since reset(): load cannot move it, unlike the clock
    last = None

    @property
    def stats(self) -> FusionStats:
        return self.fusion.stats if self.fusion is not None else FusionStats()

    @property
    def stats_per_camera(self) -> dict[str, FusionStats]:
        """Each camera's own fusion statistics, by the policy's camera names (one camera: all of them)."""
        if self.fusion is None:
            return {camera: FusionStats() for camera in self.cameras}
        per_camera = getattr(self.fusion, "stats_per_camera", None)
        return dict(per_camera) if per_camera is not None else {self.cameras[0]: self.fusion.stats}

    def reset(self) -> None:
        """Start a new episode: the next query is query 0 (a keyframe)."""
        self.step = 0
        self.episode_flops = 0
        self.last = None
        if self.fusion is not None:
            self.fusion.reset()


@contextlib.contextmanager
def restart_on_failure(policies: list) -> Iterator[None]:
    """A failure after TTF advanced leaves half a step (fused tokens stored, no attention yet): restart the
    episode state, so the next query is a keyframe rather than built on a broken one."""
    steps = [p.fusion.step if p.fusion is not None else None for p in policies]
    try:
        yield
    except Exception:
        for policy, step in zip(policies, steps):
            if policy.fusion is not None and policy.fusion.step != step:
                for state in (policy.fusion, getattr(policy, "reuse", None)):  # not every family keeps reuse state
                    if state is not None:
                        state.reset()
        raise


def shared_model(policies: list) -> torch.nn.Module:
    """The one loaded model that policies batched together share; a clear error when they do not, or when a
    policy appears twice (its episode would advance twice)."""
    model = policies[0].model
    if any(p.model is not model for p in policies):
        raise ValueError("policies batched together must share one loaded model")
    if len({id(p) for p in policies}) != len(policies):
        raise ValueError("a policy appears twice in the batch: its episode would advance twice")
    return model
