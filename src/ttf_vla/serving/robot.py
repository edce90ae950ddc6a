"""The robot side: a small `Robot` protocol, a LIBERO task as a robot, and a fixed-rate control loop.

    robot = LiberoRobot("libero_object", task_index=0)
    policy = PolicyClient("http://127.0.0.1:8000", session="libero-0")   # or an in-process OpenVLAPolicy
    result = run_control_loop(robot, policy, hz=5.0, max_steps=280, unnorm_key="libero_object_no_noops")

Each tick reads the camera, asks the policy, sends the action to the robot. A tick whose work takes longer
than the period is an *overrun*: it is logged (logger ``ttf_vla.robot``) and counted, and the loop starts
the next tick at once, without trying to catch up the lost time in a burst.
"""

from __future__ import annotations

import logging
import statistics
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Protocol

import numpy as np

from ..latency import tail_latency

log = logging.getLogger("ttf_vla.robot")


class ActPolicy(Protocol):
    """What the control loop drives: one camera image in, one action per control period out; an in-process
    `OpenVLAPolicy` and the server's `PolicyClient` both are. (A family that reads several cameras or answers
    chunks is not driven by this loop yet: `policies.base`'s `infer` is the interface it would take.)"""

    def act(self, image: np.ndarray, instruction: str, unnorm_key: str | None = None) -> np.ndarray: ...

    def reset(self) -> None: ...


class Robot(Protocol):
    instruction: str  # what the policy is asked to do

    def reset(self) -> None:
        """Start an episode (move home, reset the scene)."""

    def observe(self) -> np.ndarray:
        """The camera image the policy reads: HxWx3 uint8 RGB, already processed as the policy expects."""

    def apply(self, action: np.ndarray) -> bool:
        """Execute the policy's 7-d action; True when the episode is over (the task is done)."""

    def close(self) -> None: ...


class LiberoRobot:
    """A LIBERO task as the robot: OpenVLA's observation processing and action post-processing around it."""

    def __init__(
        self,
        suite: str,
        task_index: int,
        init_state_index: int = 0,
        center_crop: bool = True,
        resolution: int = 256,
        env=None,
    ):
        if env is None:
            from ..envs.libero import LiberoEnv

            env = LiberoEnv(suite, task_index, resolution=resolution)
        self.env = env
        self.init_state_index = init_state_index
        self.center_crop = center_crop
        self._obs = None

    @property
    def instruction(self) -> str:
        return self.env.instruction

    def reset(self) -> None:
        self._obs = self.env.reset(self.init_state_index)  # includes the settling wait steps

    def observe(self) -> np.ndarray:
        from ..envs.preprocess import preprocess_libero_frame

        if self._obs is None:
            raise RuntimeError("LiberoRobot.observe() before reset()")
        return preprocess_libero_frame(self.env.frame(self._obs), center_crop=self.center_crop)

    def apply(self, action: np.ndarray) -> bool:
        from ..envs.preprocess import postprocess_action

        self._obs, done = self.env.step(postprocess_action(action))
        return bool(done)

    def close(self) -> None:
        self.env.close()


@dataclass
class Tick:
    """Timing of one control step, in milliseconds."""

    step: int
    observe_ms: float
    act_ms: float
    apply_ms: float
    total_ms: float
    overrun: bool


@dataclass
class LoopResult:
    steps: int
    done: bool  # the robot reported the episode over (LIBERO: success)
    overruns: int
    period_ms: float | None
    wall_s: float
    ticks: list[Tick] = field(default_factory=list, repr=False)

    def summary(self) -> dict:
        def median(name: str) -> float | None:
            values = [getattr(t, name) for t in self.ticks]
            return round(statistics.median(values), 3) if values else None

        return {
            "steps": self.steps,
            "done": self.done,
            "overruns": self.overruns,
            "period_ms": self.period_ms,
            "wall_s": round(self.wall_s, 3),
            **{f"median_{name}": median(name) for name in ("observe_ms", "act_ms", "apply_ms", "total_ms")},
            "act_tail_ms": tail_latency(t.act_ms for t in self.ticks),
            "total_tail_ms": tail_latency(t.total_ms for t in self.ticks),
        }

    def to_dict(self) -> dict:
        return {**self.summary(), "ticks": [asdict(t) for t in self.ticks]}


def run_control_loop(
    robot: Robot,
    policy: ActPolicy,
    hz: float | None = 5.0,
    max_steps: int = 100,
    unnorm_key: str | None = None,
    reset: bool = True,
    on_tick: Callable[[Tick], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> LoopResult:
    """Run one episode at `hz` ticks per second (None = as fast as possible, no overruns) for at most `max_steps`.

    With `reset`, the robot and the policy start a new episode first (the policy's next step is a keyframe).
    """
    if hz is not None and not hz > 0:
        raise ValueError(f"hz must be > 0 or None, got {hz!r}")
    period = 1.0 / hz if hz is not None else None
    if reset:
        robot.reset()
        policy.reset()
    ticks: list[Tick] = []
    done = False
    start = next_tick = clock()
    for step in range(max_steps):
        t0 = clock()
        image = robot.observe()
        t1 = clock()
        action = policy.act(image, robot.instruction, unnorm_key)
        t2 = clock()
        done = robot.apply(action)
        t3 = clock()
        overrun = period is not None and t3 - t0 > period
        tick = Tick(step, (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, (t3 - t0) * 1e3, overrun)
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
