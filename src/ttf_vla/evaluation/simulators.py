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
from ..envs.protocols import protocol_named
from ..runs.processes import die_with_parent
from .workers import first_line


PRIMARY, WRIST = "primary", "wrist"


def libero_env(suite: str, task: int, resolution: int, wrist: bool = False, seed: int = 0):
    from ..envs.libero import LiberoEnv

    return LiberoEnv(suite, task, resolution=resolution, wrist=wrist, seed=seed)


def env_options(spec: dict, cameras: tuple[str, ...]) -> dict:
    """The env factory's keyword arguments beyond (suite, task, resolution): only those that differ from LIBERO's
    defaults, so a factory written for one camera and OpenVLA's seed keeps working."""
    options = {"wrist": True} if WRIST in cameras else {}  # a second camera, where the policy reads one
    seed = protocol_named(spec["protocol"]).seed_for(spec["seed"])
    if seed != 0:
        options["seed"] = seed
    return options


class EpisodeCamera:
    """What one episode's policy sees, whichever process steps the env: the env reset to the initial state
    (a scene perturbation applied), and each frame (a frame perturbation applied, the same frames for every
    setting) through the protocol's preprocessing. `spec` holds an EpisodeSpec's fields."""

    def __init__(self, spec: dict):
        self.init_state, self.center_crop = spec["init_state"], spec["center_crop"]
        self.protocol = protocol_named(spec["protocol"])
        perturbation = parse_perturbation(spec["perturb"]) if spec["perturb"] else None
        seed = () if perturbation is None else episode_seed(spec["seed"], spec["suite"], spec["task"], spec["init_state"],
                                                            perturbation.label)
        self.scene = perturbation if perturbation is not None and perturbation.scene else None
        self.scene_seed = seed if self.scene is not None else ()
        self.perturbers: dict[str, FramePerturber] = {}
        if perturbation is not None and not perturbation.scene:
            self.perturbers[PRIMARY] = FramePerturber(perturbation, seed)
            # A second camera: the same kind of perturbation, drawn independently of the third-person one.
            self.perturbers[WRIST] = FramePerturber(perturbation, episode_seed(spec["seed"], spec["suite"], spec["task"],
                                                                               spec["init_state"], perturbation.label + "|wrist"))

    def reset(self, env):
        """The first observation, after the wait steps."""
        if self.scene is None:
            return env.reset(self.init_state)
        return env.reset(self.init_state, scene=self.scene, scene_seed=self.scene_seed)

    def images(self, env, obs, step: int, cameras: tuple[str, ...], query: bool = True) -> dict[str, np.ndarray] | None:
        """Each camera's image through the protocol's preprocessing (centre crop too). Call it at every step: a
        camera delivers a frame at each (its perturbation sees them all, and a stall repeats the last one
        delivered); only a query's step (`query`) preprocesses them, the others answer None."""
        frames = {}
        for camera in cameras:
            frame = getattr(env, self.protocol.frame_method(camera))(obs)
            if camera in self.perturbers:  # what the camera delivers, before the protocol's preprocessing
                frame = self.perturbers[camera](frame, step)
            frames[camera] = frame
        if not query:
            return None
        return {camera: self.protocol.prepare(frame, self.center_crop) for camera, frame in frames.items()}

    def proprio(self, env, obs):
        return self.protocol.read_proprio(env, obs)

    def action(self, action):
        """What the env steps for a policy's action."""
        return self.protocol.env_action(action)


def _simulator_main(conn: Connection, env_factory: Callable | None) -> None:
    """A simulator process: resets and steps one episode at a time, as told (the episode spec as a dict).

    Messages: ("reset", spec, cameras, proprio) and ("step", action, query_next). Its observation is (images,
    proprio): each of `cameras`' images and, with `proprio`, the robot's, only where the next policy query
    reads them (at the reset, and after a step told `query_next`), as the local executor reads them (None
    otherwise)."""
    die_with_parent()
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer: one thread per process, not per core
    factory = env_factory or libero_env
    env, key, spec, camera, step, cameras, proprio = None, None, None, None, 0, (PRIMARY,), False

    def observe(obs, query: bool):
        return camera.images(env, obs, step, cameras, query), camera.proprio(env, obs) if query and proprio else None

    while True:
        message = conn.recv()
        if message is None:
            break
        try:
            if message[0] == "reset":
                (_, spec, cameras, proprio), info = message, {}
                options = env_options(spec, cameras)
                if key != (spec["suite"], spec["task"], spec["resolution"], cameras, options):
                    if env is not None:
                        env.close()
                    env, key = None, None
                    start = time.perf_counter()
                    env = factory(spec["suite"], spec["task"], resolution=spec["resolution"], **options)
                    key = (spec["suite"], spec["task"], spec["resolution"], cameras, options)
                    info["env_build_ms"] = round((time.perf_counter() - start) * 1000, 3)
                np.random.seed(spec["seed"])
                camera = EpisodeCamera(spec)
                start = time.perf_counter()
                obs = camera.reset(env)
                info.update(reset_ms=round((time.perf_counter() - start) * 1000, 3),
                            task_name=getattr(env, "task_name", ""), instruction=env.instruction)
                step = 0
                conn.send(("obs", observe(obs, True), info))
            else:  # ("step", action, query_next)
                start = time.perf_counter()
                obs, done = env.step(camera.action(message[1]))
                env_ms = (time.perf_counter() - start) * 1000
                step += 1
                finished = done or step >= spec["max_steps"]
                query_next = bool(message[2])
                conn.send(("done", done, env_ms) if finished else ("obs", observe(obs, query_next), env_ms))
        except Exception as error:
            conn.send(("error", first_line(error), traceback.format_exc()))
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
