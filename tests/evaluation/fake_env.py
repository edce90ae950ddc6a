"""A stand-in LIBERO env and helpers for the executor tests (local, Ray, --envs)."""

import json
import os
import signal
import time
import uuid
from pathlib import Path

import numpy as np

from ttf_vla.evaluation.episode import EpisodeSpec


class StepEnv:
    """A stand-in LIBERO env: a block moves across the frame. It records each episode's actions to
    `record`, and can raise (`raise_init`), die by SIGKILL (`die_init`, `die_times` episodes), or wait
    to be killed from outside (`hang_init`, once) at step 2 of an episode."""

    instruction = "pick up the alphabet soup and place it in the basket"
    task_name = "scripted"

    def __init__(self, suite, task, resolution=256, record=None, raise_init=None, die_init=None, die_times=1, hang_init=None):
        self.task, self.resolution, self.record = task, resolution, Path(record)
        self.raise_init, self.die_init, self.die_times, self.hang_init = raise_init, die_init, die_times, hang_init
        self.t = self.init = 0

    def reset(self, init_state):
        self.t, self.init, self.actions = 0, init_state, []
        self.file = self.record / f"task{self.task}_init{init_state}_{os.getpid()}_{uuid.uuid4().hex[:8]}.json"
        return {"t": 0}

    def frame(self, obs):
        image = np.full((self.resolution, self.resolution, 3), 120 + 10 * self.init, np.uint8)
        x = 10 + 8 * obs["t"]
        image[100:140, x : x + 30] = (200, 30, 30)
        return image

    def step(self, action):
        self.t += 1
        self.actions.append([float(a) for a in action])
        self.file.write_text(json.dumps(self.actions))
        if self.t == 2 and self.init == self.raise_init:
            raise RuntimeError("simulated physics blow-up")
        if self.t == 2 and self.init == self.die_init and self._once("died", self.die_times):
            os.kill(os.getpid(), signal.SIGKILL)  # as the OOM killer would
        if self.t == 2 and self.init == self.hang_init and self._once("hung", 1):
            (self.record / "hung.tmp").write_text(str(os.getpid()))
            (self.record / "hung.tmp").rename(self.record / "hung.pid")
            time.sleep(60)  # killed from outside meanwhile
        return {"t": self.t}, self.t >= 5

    def _once(self, what, times):
        done = len(list(self.record.glob(f"{what}_init{self.init}_*")))
        (self.record / f"{what}_init{self.init}_{done}").touch()
        return done < times

    def close(self):
        pass


def specs_for(settings=("off", "libero"), inits=(0, 1), max_steps=4):
    return [EpisodeSpec("libero_object", 0, i, s, max_steps, "libero_object_no_noops") for i in inits for s in settings]


def recorded_actions(folder: Path) -> dict:
    """{(task, init): sorted action sequences}: the setting is unknown to the env, the multiset is not."""
    episodes: dict = {}
    for file in folder.glob("task*_init*.json"):
        task, init = file.name.split("_")[:2]
        episodes.setdefault((task, init), []).append(json.loads(file.read_text()))
    return {key: sorted(value) for key, value in episodes.items()}


def comparable(lines: list[dict]) -> list[dict]:
    """The lines without what legitimately differs: timings (`*_ms`, `*_s`) and the worker's name."""
    kept = ({k: v for k, v in line.items() if not k.endswith(("_ms", "_s")) and k != "worker"} for line in lines)
    return sorted(kept, key=lambda line: (line["init_state"], line["setting"]))


class ScriptedEnv:
    """Moves a block across the frame; succeeds at `succeed_at` policy steps, raises at `fail_at`."""

    instruction = "pick up the alphabet soup and place it in the basket"
    task_name = "scripted"

    def __init__(self, suite, task, resolution=256, succeed_at=None, fail_at=None):
        self.resolution, self.succeed_at, self.fail_at = resolution, succeed_at, fail_at
        self.t = 0
        self.inits = []

    def reset(self, init_state):
        self.t = 0
        self.inits.append(init_state)
        return {"t": 0, "init": init_state}

    def frame(self, obs):
        image = np.full((self.resolution, self.resolution, 3), 120 + obs["init"], np.uint8)
        x = 10 + 8 * obs["t"]
        image[100:140, x : x + 30] = (200, 30, 30)
        return image

    def step(self, action):
        assert action.shape == (7,) and action[-1] in (-1.0, 0.0, 1.0)
        self.t += 1
        if self.fail_at is not None and self.t == self.fail_at:
            raise RuntimeError("simulated physics blow-up")
        return {"t": self.t, "init": self.inits[-1]}, self.succeed_at is not None and self.t >= self.succeed_at

    def close(self):
        pass


class TwoCameraEnv(ScriptedEnv):
    """ScriptedEnv with OFT's second camera (the block seen from the hand) and proprio; records each action."""

    def __init__(self, suite, task, resolution=256, wrist=False, **kwargs):
        super().__init__(suite, task, resolution, **kwargs)
        self.wrist, self.executed = wrist, []

    def wrist_frame(self, obs):
        return np.ascontiguousarray(self.frame(obs)[::-1])

    def proprio(self, obs):
        return np.array([0.0, 0.1, 1.0, 3.1, 0.0, 0.0, 0.03, -0.03]) + 0.01 * obs["t"]

    def step(self, action):
        self.executed.append(np.array(action))
        return super().step(action)


def two_camera_env(suite, task, resolution, wrist=False):
    return TwoCameraEnv(suite, task, resolution, wrist=wrist)


class OpenpiEnv(TwoCameraEnv):
    """TwoCameraEnv as openpi's protocol builds and steps it: it keeps the env seed it was built with, reads its
    proprio in the dtype asked for, and steps any finite action (pi0's raw chunks: a continuous gripper)."""

    def __init__(self, suite, task, resolution=256, wrist=False, seed=0, **kwargs):
        super().__init__(suite, task, resolution, wrist=wrist, **kwargs)
        self.seed, self.proprio_dtypes = seed, []

    def proprio(self, obs, dtype=np.float32):
        self.proprio_dtypes.append(np.dtype(dtype))
        return (np.array([0.0, 0.1, 1.0, 3.1, 0.0, 0.0, 0.03, -0.03]) + 0.01 * obs["t"] + 1e-9).astype(dtype)

    def step(self, action):
        assert action.shape == (7,) and np.all(np.isfinite(action))
        self.executed.append(np.array(action))
        self.t += 1
        return {"t": self.t, "init": self.inits[-1]}, self.succeed_at is not None and self.t >= self.succeed_at


def openpi_env(suite, task, resolution, wrist=False, seed=0):
    return OpenpiEnv(suite, task, resolution, wrist=wrist, seed=seed)
