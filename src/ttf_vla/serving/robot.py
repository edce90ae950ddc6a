"""The robot side: a small `Robot` protocol, a LIBERO task as a robot, and a fixed-rate control loop.

    robot = LiberoRobot("libero_object", task_index=0)
    policy = PolicyClient("http://127.0.0.1:8000", session="libero-0")   # or any in-process policy
    result = run_control_loop(robot, policy, hz=5.0, max_steps=280, unnorm_key="libero_object_no_noops")

The loop talks to `policies.base`'s interface only: each tick sends the robot one action; a tick with no action
left of the last chunk first reads the cameras (and the proprio) the policy declares and asks it for a chunk, of
which the policy's `execute` first actions run (OpenVLA: a chunk of one per tick; OpenVLA-OFT: 8 ticks per
query). A tick whose work takes longer than the period is an *overrun*: it is logged (logger ``ttf_vla.robot``)
and counted, and the loop starts the next tick at once, without trying to catch up the lost time in a burst.
"""

from __future__ import annotations

import logging
import statistics
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Protocol

import numpy as np

from ..measure.latency import tail_latency
from ..policies.base import Observation, Policy

log = logging.getLogger("ttf_vla.robot")


class Robot(Protocol):
    instruction: str  # what the policy is asked to do

    def reset(self) -> None:
        """Start an episode (move home, reset the scene)."""

    def observe(self, cameras: tuple[str, ...], proprio: bool) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """Each of `cameras`' image (HxWx3 uint8 RGB, already processed as the policy expects) and, when
        `proprio`, the robot's proprioceptive state (else None)."""

    def apply(self, action: np.ndarray) -> bool:
        """Execute the policy's 7-d action; True when the episode is over (the task is done)."""

    def close(self) -> None: ...


class LiberoRobot:
    """A LIBERO task as the robot: a LIBERO protocol's observation processing and action handling around it
    (`envs.protocols`: OpenVLA's by default, openpi's for pi0; the wrist camera rendered when `wrist`, for policies
    that read it). `center_crop` None: the protocol's."""

    def __init__(
        self,
        suite: str,
        task_index: int,
        init_state_index: int = 0,
        center_crop: bool | None = True,
        resolution: int = 256,
        env=None,
        wrist: bool = False,
        protocol: str = "openvla",
    ):
        from ..envs.protocols import REFERENCE_SEED, protocol_named

        self.protocol = protocol_named(protocol)
        self.center_crop = self.protocol.check_center_crop(center_crop)
        if env is None:
            from ..envs.libero import LiberoEnv

            seed = self.protocol.seed_for(REFERENCE_SEED)  # no run here: its default seed, where the protocol takes the run's
            env = LiberoEnv(suite, task_index, resolution=resolution, wrist=wrist, seed=seed)
        self.env = env
        self.init_state_index = init_state_index
        self._obs = None

    @property
    def instruction(self) -> str:
        return self.env.instruction

    def reset(self) -> None:
        self._obs = self.env.reset(self.init_state_index)  # includes the settling wait steps

    def observe(self, cameras: tuple[str, ...] = ("primary",), proprio: bool = False):
        if self._obs is None:
            raise RuntimeError("LiberoRobot.observe() before reset()")
        methods = {c: self.protocol.frame_method(c) for c in cameras}  # a camera LIBERO does not render: refused
        images = {c: self.protocol.prepare(getattr(self.env, m)(self._obs), self.center_crop) for c, m in methods.items()}
        return images, self.protocol.read_proprio(self.env, self._obs) if proprio else None

    def apply(self, action: np.ndarray) -> bool:
        self._obs, done = self.env.step(self.protocol.env_action(action))
        return bool(done)

    def close(self) -> None:
        self.env.close()


@dataclass
class Tick:
    """Timing of one control step, in milliseconds (`query`: the policy was asked; else observe and act are 0)."""

    step: int
    observe_ms: float
    act_ms: float
    apply_ms: float
    total_ms: float
    overrun: bool
    query: bool = True


@dataclass
class LoopResult:
    steps: int
    done: bool  # the robot reported the episode over (LIBERO: success)
    overruns: int
    period_ms: float | None
    wall_s: float
    ticks: list[Tick] = field(default_factory=list, repr=False)

    def summary(self) -> dict:
        queries = [t for t in self.ticks if t.query]

        def median(name: str) -> float | None:
            values = [getattr(t, name) for t in (queries if name in ("observe_ms", "act_ms") else self.ticks)]
            return round(statistics.median(values), 3) if values else None

        return {
            "steps": self.steps,
            "done": self.done,
            "overruns": self.overruns,
            "period_ms": self.period_ms,
            "wall_s": round(self.wall_s, 3),
            **{f"median_{name}": median(name) for name in ("observe_ms", "act_ms", "apply_ms", "total_ms")},
            "queries": len(queries),
            "act_tail_ms": tail_latency(t.act_ms for t in queries),
            "total_tail_ms": tail_latency(t.total_ms for t in self.ticks),
        }

    def to_dict(self) -> dict:
        return {**self.summary(), "ticks": [asdict(t) for t in self.ticks]}


def run_control_loop(
    robot: Robot,
    policy: Policy,
    hz: float | None = 5.0,
    max_steps: int = 100,
    unnorm_key: str | None = None,
    reset: bool = True,
    on_tick: Callable[[Tick], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> LoopResult:
    """Run one episode at `hz` ticks per second (None = as fast as possible, no overruns) for at most `max_steps`
    actions. With `reset`, the robot and the policy start a new episode first (the policy's next query is a
    keyframe)."""
    if hz is not None and not hz > 0:
        raise ValueError(f"hz must be > 0 or None, got {hz!r}")
    period = 1.0 / hz if hz is not None else None
    if reset:
        robot.reset()
        policy.reset()
    ticks: list[Tick] = []
    plan: list[np.ndarray] = []
    done = False
    start = next_tick = clock()
    for step in range(max_steps):
        t0 = clock()
        query = not plan
        if query:
            images, proprio = robot.observe(tuple(policy.cameras), bool(policy.proprio_dim))
        t1 = clock()
        if query:
            chunk = np.asarray(policy.infer(Observation(images, robot.instruction, proprio, unnorm_key)))
            if chunk.ndim != 2 or len(chunk) < 1:
                raise ValueError(f"the policy answered {chunk.shape}; a chunk is [actions, action_dim]")
            plan = list(chunk[: max(1, int(policy.execute))])
        t2 = clock()
        done = robot.apply(plan.pop(0))
        t3 = clock()
        overrun = period is not None and t3 - t0 > period
        tick = Tick(step, (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, (t3 - t0) * 1e3, overrun, query)
        ticks.append(tick)
        if overrun:
            log.warning(
                "step %d overran: %.1f ms > %.1f ms period (observe %.1f, policy %.1f, robot %.1f)",
                step, tick.total_ms, period * 1e3, tick.observe_ms, tick.act_ms, tick.apply_ms,
            )
        if on_tick is not None:
            on_tick(tick)
        if done or step == max_steps - 1:
            break
        if period is not None:
            next_tick += period
            delay = next_tick - clock()
            if delay > 0:
                sleep(delay)
            else:
                next_tick = clock()  # late: start the next tick now, do not burst to catch up
    return LoopResult(
        steps=len(ticks),
        done=bool(done),
        overruns=sum(t.overrun for t in ticks),
        period_ms=period * 1e3 if period is not None else None,
        wall_s=clock() - start,
        ticks=ticks,
    )
