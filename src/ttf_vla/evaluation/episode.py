"""One LIBERO episode: a plain function from an `EpisodeSpec` to its result line.

A `WorkerContext` holds what is expensive (the loaded checkpoint, the current task's env, one policy
per TTF setting, all sharing the weights) for the life of a worker process or actor; `run_episode`
is all an executor calls.
"""

from __future__ import annotations

import hashlib
import random
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..envs.simulator import simulator_stack
from ..policies import Observation, Policy, load_any_checkpoint, policy_for, unnorm_keys_of
from .simulators import EpisodeCamera, env_options, libero_env
from .workers import first_line

SEED = 7  # OpenVLA's LIBERO evaluation seeds everything with 7


@dataclass(frozen=True, order=True)
class EpisodeSpec:
    """Everything that decides an episode's outcome. Settings with equal (suite, task, init_state, perturb)
    are paired."""

    suite: str
    task: int
    init_state: int
    setting: str  # `off`, a preset, or `preset:key=value,...`
    max_steps: int
    unnorm_key: str | None  # None: the checkpoint carries one set of statistics (its family's, no keys)
    center_crop: bool = True
    seed: int = SEED
    resolution: int = 256
    perturb: str = ""  # a canonical perturbation label (envs.perturb), "" for the unperturbed arm
    protocol: str = "openvla"  # the family's LIBERO protocol (envs.protocols), by name

    @property
    def key(self) -> tuple:
        return (self.suite, self.task, self.init_state, self.setting, self.perturb)

    def to_dict(self) -> dict:
        fields = asdict(self)
        if not self.perturb:
            del fields["perturb"]  # unperturbed lines stay exactly as they were before perturbations existed
        if self.protocol == "openvla":
            del fields["protocol"]  # so do the lines of OpenVLA's protocol, from before protocols were declared
        return fields


@dataclass(frozen=True)
class ModelSource:
    """Where a worker gets its model: picklable, so worker processes and actors load it themselves."""

    checkpoint: str
    dtype: str = "fp32"
    device: str = "cpu"

    def load(self):
        dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
        return load_any_checkpoint(self.checkpoint, dtype=dtypes[self.dtype], device=self.device)


class WorkerContext:
    """A worker's long-lived state: one checkpoint, the env of the task it ran last, policies per setting."""

    def __init__(self, source: ModelSource, env_factory: Callable[..., Any] | None = None, video_dir: str | None = None):
        self.source = source
        self.checkpoint = source.load()
        self.env_factory = env_factory or libero_env
        self.video_dir = Path(video_dir) if video_dir else None
        self._env = None
        self._env_key: tuple | None = None
        self._policies: dict[str, Policy] = {}
        self.probe = policy_for(self.checkpoint)  # what the family's policy reads (its cameras: what the env renders)
        self._warm_up(self.probe)

    def _warm_up(self, policy: Policy) -> None:
        """One throw-away query, so the first episode's step times do not include one-off start-up costs."""
        black = np.zeros((224, 224, 3), np.uint8)
        keys = unnorm_keys_of(self.checkpoint)
        policy.infer(warm_up_observation(policy, None if keys is None else keys[0], black))

    def env(self, spec: EpisodeSpec):
        """The task's env, built when the task changes; `last_build_ms` says what building it cost."""
        options = env_options(asdict(spec), self.probe.cameras)  # a wrist camera, the protocol's env seed
        key = (spec.suite, spec.task, spec.resolution, options)
        self.last_build_ms = 0.0
        if self._env_key != key:
            self.close_env()
            start = time.perf_counter()
            self._env = self.env_factory(spec.suite, spec.task, resolution=spec.resolution, **options)
            self.last_build_ms = (time.perf_counter() - start) * 1000
            self._env_key = key
        return self._env

    def policy(self, setting: str) -> Policy:
        if setting not in self._policies:
            self._policies[setting] = policy_for(self.checkpoint, setting=setting, keep_history=self.video_dir is not None)
        return self._policies[setting]

    def close_env(self) -> None:
        if self._env is not None:
            try:
                self._env.close()
            finally:
                self._env, self._env_key = None, None

    def close(self) -> None:
        self.close_env()


def run_episode(spec: EpisodeSpec, context: WorkerContext) -> dict:
    """Run one episode; an exception becomes an `error` (with `traceback`), never a silent failure."""
    start = time.perf_counter()
    result: dict[str, Any] = {**spec.to_dict(), "success": False, "steps": 0, "error": None, "simulator": simulator_stack()}
    env_ms = 0.0
    step_ms: list[float] = []  # each policy step, for tail latency (the report's p50 / p90 / p99 / max)
    frames: list = []  # for the video: each query's images, one per camera
    policy = None
    actions = hashlib.sha256()  # every action of the episode, in order: equal digests, equal actions
    chunk: list[np.ndarray] = []  # the rest of the last chunk, executed open loop before the next query
    try:
        _seed_everything(spec.seed)
        camera = EpisodeCamera(asdict(spec))
        policy = context.policy(spec.setting)
        policy.reset()
        env = context.env(spec)  # built once per task and worker: not counted as env time
        result["env_build_ms"] = round(context.last_build_ms, 3)
        t = time.perf_counter()
        obs = camera.reset(env)  # includes the wait steps
        result["reset_ms"] = round((time.perf_counter() - t) * 1000, 3)
        result.update(task_name=getattr(env, "task_name", ""), instruction=env.instruction)
        for step in range(spec.max_steps):
            images = camera.images(env, obs, step, policy.cameras, query=not chunk)  # every step: each camera's stream
            if not chunk:
                if context.video_dir is not None:
                    frames.append(images)
                observation = Observation(images, env.instruction, camera.proprio(env, obs) if policy.proprio_dim else None,
                                          spec.unnorm_key)
                t = time.perf_counter()
                chunk = list(policy.infer(observation)[:policy.execute])
                step_ms.append((time.perf_counter() - t) * 1000)
            action = chunk.pop(0)
            actions.update(np.asarray(action, dtype=np.float64).tobytes())
            t = time.perf_counter()
            obs, done = env.step(camera.action(action))
            env_ms += (time.perf_counter() - t) * 1000
            result["steps"] += 1
            if done:
                result["success"] = True
                break
    except Exception as error:  # recorded, reported, and counted apart from failures
        result["error"] = first_line(error)
        result["traceback"] = traceback.format_exc()
        context.close_env()  # an env that raised may be broken; build a fresh one next time
    result.update(episode_fields(policy, actions, step_ms, env_ms, time.perf_counter() - start))
    if context.video_dir is not None and frames and result["error"] is None:
        result["video"] = str(_save_video(context.video_dir, spec, frames, policy))
    return result


def episode_fields(policy: Policy | None, actions, step_ms: list[float], env_ms: float, episode_s: float) -> dict:
    """What an episode line says about its policy and its time, whichever executor ran it. `step_ms` has one
    entry per policy query: per step where a query answers one step, else per chunk (the line counts `queries`)."""
    stats = policy.stats if policy is not None else None
    fields = dict(
        actions=actions.hexdigest()[:16],
        # The whole setting (TTF fields plus the reuse kind), so ttf-kqv and libero never pool in a sweep.
        ttf=None if policy is None or policy.setting.kind == "off" else policy.setting.to_dict(),
        fusion_rate=stats.fusion_rate if stats else 0.0,
        reused_slots=stats.reused_slots if stats else 0,
        total_slots=stats.total_slots if stats else 0,
        policy_ms=round(sum(step_ms), 3),
        policy_flops=policy.episode_flops if policy is not None else 0,
        policy_step_ms=[round(ms, 2) for ms in step_ms],
        env_ms=round(env_ms, 3),
        episode_s=round(episode_s, 3),
    )
    if policy is None:
        return fields
    if policy.execute > 1:
        fields["queries"] = len(step_ms)
    if policy.fusion is None:  # the baseline reuses nothing; count its slots so fusion rates compare like for like
        fields["total_slots"] = len(step_ms) * policy.slots_per_query
    elif len(policy.cameras) > 1:  # each camera's own slots: the wrist view moves with the hand, the third-person one mostly not
        per_camera = policy.stats_per_camera
        fields["reused_slots_per_camera"] = {camera: s.reused_slots for camera, s in per_camera.items()}
        fields["total_slots_per_camera"] = {camera: s.total_slots for camera, s in per_camera.items()}
    return fields


def warm_up_observation(policy: Policy, unnorm_key: str | None, image: np.ndarray) -> Observation:
    """A throw-away query's observation: `image` for every camera, a zero proprio where one is read."""
    proprio = np.zeros(policy.proprio_dim) if policy.proprio_dim else None
    return Observation({camera: image for camera in policy.cameras}, "warm up", proprio, unnorm_key)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def episode_name(spec: EpisodeSpec) -> str:
    def safe(text: str) -> str:
        return "".join(c if c.isalnum() or c in "-_" else "_" for c in text)

    name = f"{spec.suite}_task{spec.task:02d}_init{spec.init_state:02d}_{safe(spec.setting)}"
    return f"{name}_{safe(spec.perturb)}" if spec.perturb else name


def _save_video(video_dir: Path, spec: EpisodeSpec, frames: list, policy: Policy) -> Path:
    """An animated GIF of the policy's view, with TTF's recompute mask drawn over each frame: one frame per
    query, several cameras side by side, each with its own masks."""
    from PIL import Image

    history = policy.fusion.history if policy.fusion is not None else []
    shown = []
    for i, images in enumerate(frames):
        step = history[i] if i < len(history) else None
        if len(images) > 1:  # `step` holds each camera's FusionStep
            frame = np.concatenate([_with_masks(image, None if step is None else step[camera])
                                    for camera, image in images.items()], axis=1)
        else:
            frame = _with_masks(next(iter(images.values())), step)
        shown.append(Image.fromarray(frame))
    video_dir.mkdir(parents=True, exist_ok=True)
    path = video_dir / f"{episode_name(spec)}.gif"
    shown[0].save(path, save_all=True, append_images=shown[1:], duration=100, loop=0)
    return path


def _with_masks(frame: np.ndarray, step) -> np.ndarray:
    """`frame` with one FusionStep's masks drawn over it (DINO's; the towers' masks differ only in their units)."""
    from .mask_pictures import overlay_masks

    if step is None:
        return frame
    pixel = step.pixel_changed["dino"][0].cpu().numpy() if step.pixel_changed else None
    attention = step.attention_topk[0].cpu().numpy() if step.attention_topk is not None else None
    return overlay_masks(frame, step.recompute["dino"][0].cpu().numpy(), pixel, attention, step.is_keyframe)
