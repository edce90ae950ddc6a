"""The simulator processes of `eval libero --envs`: each resets and steps one episode at a time, as the model
process tells it over a pipe. They import no torch and hold no model (the episode spec arrives as a dict)."""

from __future__ import annotations

import os
import time
import traceback
from multiprocessing import get_context
from multiprocessing.connection import Connection
from typing import Callable

import numpy as np

from ..envs.perturb import FramePerturber, episode_seed, parse_perturbation
from .workers import die_with_parent


def libero_env(suite: str, task: int, resolution: int):
    from ..envs.libero import LiberoEnv

    return LiberoEnv(suite, task, resolution=resolution)


def _simulator_main(conn: Connection, env_factory: Callable | None) -> None:
    """A simulator process: resets and steps one episode at a time, as told (the episode spec as a dict)."""
    die_with_parent()
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer: one thread per process, not per core
    from ..envs.preprocess import postprocess_action, preprocess_libero_frame

    factory = env_factory or libero_env
    env, key, spec, perturb_frame, step = None, None, None, None, 0

    def observe(obs) -> np.ndarray:
        frame = env.frame(obs)
        if perturb_frame is not None:  # what the camera delivers, before the protocol's preprocessing
            frame = perturb_frame(frame, step)
        return preprocess_libero_frame(frame, center_crop=spec["center_crop"])

    while True:
        message = conn.recv()
        if message is None:
            break
        try:
            if message[0] == "reset":
                spec, info = message[1], {}
                if key != (spec["suite"], spec["task"], spec["resolution"]):
                    if env is not None:
                        env.close()
                    env, key = None, None
                    start = time.perf_counter()
                    env = factory(spec["suite"], spec["task"], resolution=spec["resolution"])
                    key = (spec["suite"], spec["task"], spec["resolution"])
                    info["env_build_ms"] = round((time.perf_counter() - start) * 1000, 3)
                np.random.seed(spec["seed"])
                perturbation = parse_perturbation(spec["perturb"]) if spec["perturb"] else None
                perturb_frame = None
                if perturbation is not None and not perturbation.scene:
                    seed = episode_seed(spec["seed"], spec["suite"], spec["task"], spec["init_state"], perturbation.label)
                    perturb_frame = FramePerturber(perturbation, seed)
                start = time.perf_counter()
                scene = perturbation if perturbation is not None and perturbation.scene else None
                obs = env.reset(spec["init_state"], scene=scene) if scene is not None else env.reset(spec["init_state"])
                info.update(reset_ms=round((time.perf_counter() - start) * 1000, 3),
                            task_name=getattr(env, "task_name", ""), instruction=env.instruction)
                step = 0
                conn.send(("obs", observe(obs), info))
            else:  # ("step", action)
                start = time.perf_counter()
                obs, done = env.step(postprocess_action(message[1]))
                env_ms = (time.perf_counter() - start) * 1000
                step += 1
                conn.send(("done", done, env_ms) if done or step >= spec["max_steps"] else ("obs", observe(obs), env_ms))
        except Exception as error:
            conn.send(("error", f"{type(error).__name__}: {error}".splitlines()[0][:500], traceback.format_exc()))
            if env is not None:  # an env that raised may be broken; build a fresh one next time
                try:
                    env.close()
                except Exception:
                    pass
            env, key = None, None
    if env is not None:
        env.close()


class Simulator:
    """One simulator process and the pipe to it."""

    def __init__(self, env_factory: Callable | None):
        self.env_factory = env_factory
        self.start()

    def start(self) -> None:
        self.conn, child = get_context("spawn").Pipe()
        self.process = get_context("spawn").Process(target=_simulator_main, args=(child, self.env_factory), daemon=True)
        self.process.start()
        child.close()

    def restart(self) -> None:
        self.process.kill()
        self.process.join(10)
        self.conn.close()
        self.start()

    def close(self) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.process.join(10)
        if self.process.is_alive():
            self.process.kill()
