"""Collect scripted demonstrations: the expert acts from privileged state, the policy's view is stored.

Each attempt is one random placement (`LiberoEnv.reset_random(seed)`, never one of the 50 fixed
evaluation states). With `noise` > 0 the executed action is the expert's plus Gaussian noise on the
translation (DART), while the stored action is the expert's clean answer to the state reached, so the
data shows how to recover from small drifts; `gripper_noise` adds bursts of inverted gripper commands.
Only successful attempts are kept. With `policy` set, that checkpoint drives instead and the expert
labels every state it reaches (DAgger); those rollouts are all kept. With `twin_look` (a texture
perturbation), every stored frame is rendered a second time in that look from the same state
(`envs.looks.TextureLook`), and a share `twin_drives` of the policy's rollouts is driven by that view: the
pairs a drift alignment (`train --align-to`) learns from, on the states a drifted policy reaches.
"""

from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from ..runs.processes import die_with_parent, exclusive
from ..runs.progress import Progress
from .expert import SIDE_GRIP_BELOW_TOP
from .store import MANIFEST_FILE, FORMAT, Episode, append_attempt, episode_file, read_attempts, write_episode

SEED_STRIDE = 100_000  # attempt k of task t uses placement seed seed + t * SEED_STRIDE + k


@dataclass(frozen=True)
class CollectConfig:
    suite: str = "libero_object"
    tasks: tuple[int, ...] = (0, 1, 2)
    episodes: int = 50  # kept (successful) episodes per task
    max_attempts: int = 0  # per task; 0 means 2 x episodes
    noise: float = 0.1
    gripper_noise: float = 0.0  # per-step chance of a burst of inverted gripper commands
    policy: str = ""  # a checkpoint that drives the robot (DAgger); the expert only labels
    beta: float = 0.0  # with a policy: per-step chance that the expert's action is executed instead
    side_approach: float = 0.0  # metres behind the object (-x) where the expert comes down, to slide in at grip height
    grip_below_top: float = SIDE_GRIP_BELOW_TOP  # side approach: how far below the object's top the grip site may go
    seed: int = 0
    max_steps: int = 0  # 0 means the suite's evaluation budget
    workers: int = 1
    scene: str = ""  # a scene perturbation drawn per attempt from its seed (`texture:srgb=0.5`: domain randomisation)
    allow_sim_drift: bool = False  # collect on a simulator stack that is not the benchmark's (the manifest records it)
    twin_look: str = ""  # a texture perturbation: every stored frame also rendered in it (`twin_frames`)
    twin_drives: float = 0.0  # with a policy and a twin look: the share of rollouts it drives from the twin view

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if not self.tasks:
            raise ValueError("tasks must name at least one task index")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0, got {self.noise}")
        if not 0 <= self.beta <= 1:
            raise ValueError(f"beta is a per-step probability in [0, 1], got {self.beta}")
        if self.beta > 0 and not self.policy:
            raise ValueError("beta mixes the policy's and the expert's actions; it needs a policy checkpoint")
        if not 0 <= self.gripper_noise < 1:
            raise ValueError(f"gripper_noise is a per-step probability in [0, 1), got {self.gripper_noise}")
        if not 0 <= self.side_approach <= 0.1:
            raise ValueError(f"side_approach is in metres, within [0, 0.1], got {self.side_approach}")
        if not 0.005 <= self.grip_below_top <= 0.03:
            raise ValueError(f"grip_below_top is in metres, within [0.005, 0.03] (the palm is ~33 mm above the grip site), "
                             f"got {self.grip_below_top}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.scene:
            from ..envs.perturb import parse_perturbation

            perturbation = parse_perturbation(self.scene)
            if not perturbation.scene:
                raise ValueError(f"scene {self.scene!r} perturbs frames; demonstrations take a scene perturbation "
                                 "(light:.., camera:.., texture:..), applied at each reset")
            object.__setattr__(self, "scene", perturbation.label)  # canonical, so a resume compares like with like
        if self.twin_look:
            from ..envs.perturb import parse_perturbation

            look = parse_perturbation(self.twin_look)
            if look.kind != "texture":
                raise ValueError(f"twin_look {self.twin_look!r}: a twin look changes textures only "
                                 "(texture:srgb=P,gain=G,marked=M; texture:marked=1 is MuJoCo 3.17's look)")
            object.__setattr__(self, "twin_look", look.label)
        if not 0 <= self.twin_drives <= 1:
            raise ValueError(f"twin_drives is a share of the rollouts, in [0, 1], got {self.twin_drives}")
        if self.twin_drives > 0 and not (self.policy and self.twin_look):
            raise ValueError("twin_drives lets the policy drive from the twin look's view: it needs a policy and a twin_look")

    @property
    def attempt_cap(self) -> int:
        return self.max_attempts or 2 * self.episodes

    def manifest(self) -> dict:
        return {"format": FORMAT, "suite": self.suite, "tasks": list(self.tasks), "noise": self.noise,
                "gripper_noise": self.gripper_noise, "policy": self.policy, "beta": self.beta, "seed": self.seed,
                "side_approach": self.side_approach, "grip_below_top": self.grip_below_top, "scene": self.scene,
                "twin_look": self.twin_look, "twin_drives": self.twin_drives,
                "frames": "rotated 180, JPEG q95 round trip, Lanczos-3 to 224 (no centre crop); wrist_frames the same",
                "proprio": "eef position (3), eef orientation as axis-angle (3), finger joints (2)",
                "actions": "expert's clean 7-D LIBERO action (OSC_POSE deltas; gripper -1 open, +1 close)"}


_env_cache: dict = {}
_policy_cache: dict = {}


_worker_threads = 0  # set in each worker; applied to torch when a policy is loaded (expert-only runs skip torch)


def _init_worker(threads: int) -> None:
    die_with_parent()
    global _worker_threads
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    _worker_threads = threads


class Driver:
    """A checkpoint driving the robot (TTF off) as the evaluation protocol runs it: a query when the last chunk
    is spent (OpenVLA: every step), from the centre-cropped image of each camera the policy reads (and the
    proprio where it reads one), the chunk executed open loop. `act` takes the raw camera frames and answers
    the LIBERO action."""

    def __init__(self, checkpoint, unnorm_key: str):
        from ..policies import policy_for

        self.policy = policy_for(checkpoint, setting="off")
        self.unnorm_key = unnorm_key
        self.queue: list[np.ndarray] = []

    def reset(self) -> None:
        self.policy.reset()
        self.queue = []

    def act(self, frame: np.ndarray, wrist_frame: np.ndarray, state: np.ndarray, instruction: str) -> np.ndarray:
        from ..envs.preprocess import postprocess_action, preprocess_libero_frame
        from ..policies import Observation

        if not self.queue:
            frames = {"primary": frame, "wrist": wrist_frame}  # what the collection's env renders
            images = {camera: preprocess_libero_frame(frames[camera], center_crop=True) for camera in self.policy.cameras}
            observation = Observation(images, instruction, state if self.policy.proprio_dim else None, self.unnorm_key)
            self.queue = list(self.policy.infer(observation)[:self.policy.execute])
        return postprocess_action(self.queue.pop(0))


def _driver(path: str, suite: str) -> Driver:
    """The checkpoint at `path` (either family) as this worker's `Driver`, with its statistics key for `suite`."""
    if path not in _policy_cache:
        import torch

        from ..envs.tasks import unnorm_key_for_suite
        from ..policies import load_any_checkpoint

        if _worker_threads:
            torch.set_num_threads(_worker_threads)
        checkpoint = load_any_checkpoint(path, dtype=torch.float32)
        _policy_cache.clear()
        _policy_cache[path] = Driver(checkpoint, unnorm_key_for_suite(checkpoint.norm_stats, suite))
    return _policy_cache[path]


def run_attempt(root: str, config: CollectConfig, task: int, seed: int) -> dict:
    """One attempt in this process (the env is kept while the task stays the same).

    The expert drives and only its successes are kept; or, with `config.policy`, that checkpoint drives
    and the expert labels every state it reaches, so every rollout is kept (DAgger). Either way the
    executed action carries the `noise` and `gripper_noise` perturbations; the stored one is clean.
    """
    suite, policy = config.suite, config.policy
    from ..envs.libero import LiberoEnv, proprio
    from ..envs.tasks import max_steps as suite_steps
    from ..envs.looks import TextureLook
    from ..envs.perturb import parse_perturbation
    from ..envs.preprocess import preprocess_libero_frame
    from .expert import Perturbation, ScriptedExpert

    # The model first: importing timm/torchvision after MuJoCo's EGL context is up segfaults.
    driver = _driver(policy, suite) if policy else None
    key = (suite, task)
    if key not in _env_cache:
        for env in _env_cache.values():
            env.close()
        _env_cache.clear()
        _env_cache[key] = LiberoEnv(suite, task, wrist=True)  # the wrist view is stored for OpenVLA-OFT
    env = _env_cache[key]
    budget = config.max_steps or suite_steps(suite)
    start = time.perf_counter()
    perturbation = Perturbation(np.random.default_rng(seed), config.noise, config.gripper_noise)
    mixing = np.random.default_rng([seed, 1])
    look = TextureLook(parse_perturbation(config.twin_look), np.random.default_rng([seed, 3])) if config.twin_look else None
    twin_driven = driver is not None and np.random.default_rng([seed, 2]).random() < config.twin_drives
    obs = env.reset_random(seed, scene=parse_perturbation(config.scene) if config.scene else None, look=look)
    expert = ScriptedExpert(env, side_approach=config.side_approach, grip_below_top=config.grip_below_top)
    expert.reset(obs)
    if driver is not None:
        driver.reset()
    frames, wrist_frames, twin_frames, states, actions, done = [], [], [], [], [], False
    for _ in range(budget):
        frame, wrist_frame, state = env.frame(obs), env.wrist_frame(obs), proprio(obs)
        frames.append(preprocess_libero_frame(frame, center_crop=False))
        twin = look.frame if look is not None else None
        if twin is not None:
            twin_frames.append(preprocess_libero_frame(twin, center_crop=False))
        wrist_frames.append(preprocess_libero_frame(wrist_frame, center_crop=False))
        states.append(state)
        action = expert.act(obs)
        actions.append(action)
        if driver is not None and not mixing.random() < config.beta:
            action = driver.act(twin if twin_driven else frame, wrist_frame, state, env.instruction)
        obs, done = env.step(perturbation(action))
        if done:
            break
    kept = bool(done) or driver is not None
    line = {"task": task, "seed": seed, "success": bool(done), "steps": len(actions), "kept": kept,
            "instruction": env.instruction, "seconds": round(time.perf_counter() - start, 2)}
    if look is not None:
        line["twin_driven"] = twin_driven
    if kept:
        write_episode(root, Episode(np.stack(frames), np.stack(actions).astype(np.float32), env.instruction, task, seed,
                                    wrist_frames=np.stack(wrist_frames), proprio=np.stack(states),
                                    twin_frames=np.stack(twin_frames) if look is not None else None))
    return line


def write_manifest(root: Path, config: CollectConfig, simulator: dict) -> None:
    """Start `root`'s manifest, or check it (`check_manifest`) and add the config's tasks to it."""
    root.mkdir(parents=True, exist_ok=True)
    (root / MANIFEST_FILE).write_text(json.dumps(check_manifest(root, config, simulator), indent=2))


def check_manifest(root: Path, config: CollectConfig, simulator: dict) -> dict:
    """`root`'s manifest as this run leaves it: new, or the old one with the config's tasks added, once checked
    that the demos it holds were collected with `config`'s settings (every one but the task list, which a rerun
    may extend) and on the `simulator` stack it records. A folder written before manifests recorded the stack
    keeps no record."""
    manifest = root / MANIFEST_FILE
    if not manifest.is_file():
        return {**config.manifest(), "simulator": simulator}
    old, wanted = json.loads(manifest.read_text()), config.manifest()
    if "simulator" in old and old["simulator"] != simulator:
        from ..envs.simulator import describe_stack

        raise ValueError(f"{root} holds demos simulated on another stack ({describe_stack(old['simulator'])}); this run "
                         f"is on {describe_stack(simulator)}. One demos folder holds one simulator stack: use another --out")
    if old.get("format") != FORMAT:
        raise ValueError(f"{root} holds demos of format {old.get('format')} (this version writes format {FORMAT}, "
                         "with wrist frames and proprio); collect into another --out")
    fields = CollectConfig.__dataclass_fields__
    for field in (f for f in wanted if f in fields and f != "tasks"):
        recorded = old.get(field, fields[field].default)
        if field == "scene" and recorded:  # by meaning: a label written before its kind gained a key still matches
            from ..envs.perturb import parse_perturbation

            recorded = parse_perturbation(recorded).label
        if recorded != wanted[field]:
            raise ValueError(f"{root} holds demos with {field}={old.get(field)!r}; this run asks {wanted[field]!r}. Use another --out.")
    return {**old, "tasks": sorted(set(old.get("tasks", [])) | set(config.tasks))}


def collect(config: CollectConfig, out: str | Path, stream=None) -> dict[int, dict]:
    """Collect until every task has `episodes` kept episodes (or its attempt cap); resumable.

    Returns per task: attempts, successes, kept, expert success rate, mean steps of kept episodes.
    """
    from ..envs import libero  # noqa: F401  (sets MUJOCO_GL's headless default, part of the stack recorded below)
    from ..envs.simulator import check_simulator

    stream = stream or sys.stderr
    simulator = check_simulator(config.allow_sim_drift)  # a model trained on these frames learns this stack's look
    if config.policy:  # fail here, not in every worker
        from ..policies import inspect_any_checkpoint

        inspect_any_checkpoint(config.policy)
    with exclusive(out, "ttf-vla demos collect"):
        return _collect(config, Path(out), simulator, stream)


def _collect(config: CollectConfig, root: Path, simulator: dict, stream) -> dict[int, dict]:
    write_manifest(root, config, simulator)
    done = finished_attempts(root)
    kept_now, successes_now = _kept(config, done, "kept"), _kept(config, done, "success")
    # Expert runs keep only successes, so the bar's own rate would read 100%: the expert's rate over
    # all attempts goes in the line instead. Policy rollouts are all kept, so there the bar's rate is right.
    progress = Progress(len(config.tasks) * config.episodes, done=kept_now, successes=successes_now, stream=stream,
                        show_success=bool(config.policy))
    threads = max(1, (os.cpu_count() or 1) // config.workers)
    jobs = pending_attempts(config, done)
    while jobs:  # each round tops up the tasks whose attempts failed
        _run(jobs, config, str(root), threads, lambda line: _record(root, done, line, progress))
        jobs = pending_attempts(config, done)
    progress.close()
    return summarize(root, config.tasks)


def finished_attempts(root: Path) -> dict[tuple[int, int], dict]:
    """`root`'s attempt lines by (task, seed); a kept attempt whose file is gone (deleted by hand) is run again."""
    done = {(a["task"], a["seed"]): a for a in read_attempts(root)}
    return {k: a for k, a in done.items() if not a["kept"] or episode_file(root, *k).is_file()}


def pending_attempts(config: CollectConfig, done: dict[tuple[int, int], dict]) -> list[tuple[int, int]]:
    """The (task, seed) attempts still to run: enough to reach `episodes` kept per task, within its attempt cap."""
    jobs = []
    for task in config.tasks:
        lines = [a for (t, _), a in done.items() if t == task]
        need = config.episodes - sum(a["kept"] for a in lines)
        tried = {a["seed"] for a in lines}
        k = 0
        while need > 0 and len(tried) < config.attempt_cap:
            seed = config.seed + task * SEED_STRIDE + k
            if seed not in tried:
                jobs.append((task, seed))
                tried.add(seed)
                need -= 1
            k += 1
    return jobs


def _kept_per_task(config: CollectConfig, done: dict[tuple[int, int], dict], field: str = "kept") -> dict[int, int]:
    """Per task, its kept attempts with `field` true, at most `episodes`: what counts towards the plan."""
    return {task: min(config.episodes, sum(a["kept"] and a[field] for (t, _), a in done.items() if t == task))
            for task in config.tasks}


def _kept(config: CollectConfig, done: dict[tuple[int, int], dict], field: str) -> int:
    return sum(_kept_per_task(config, done, field).values())


def dry_run(config: CollectConfig, out: str | Path) -> str:
    """What `collect` would do, checked as it checks (simulator, the folder's settings), without running or
    writing: the episodes kept per task and the attempts still to run."""
    from ..envs import libero  # noqa: F401  (MUJOCO_GL's default, part of the stack compared below)
    from ..envs.simulator import check_simulator

    root = Path(out)
    check_manifest(root, config, check_simulator(config.allow_sim_drift))
    done = finished_attempts(root)
    kept = _kept_per_task(config, done)
    total = len(config.tasks) * config.episodes
    open_tasks = {task for task, _ in pending_attempts(config, done)}
    capped = [task for task, n in kept.items() if n < config.episodes and task not in open_tasks]
    state = f"{sum(config.episodes - kept[t] for t in open_tasks)} to go" if open_tasks else "done"
    if capped:
        state += f" (tasks {capped} reached their attempt cap)"
    per_task = ", ".join(f"{task}: {n}/{config.episodes}" for task, n in kept.items())
    return f"{out}: {sum(kept.values())} of {total} episodes kept (task {per_task}); {state}"


def _record(root: Path, done: dict, line: dict, progress: Progress) -> None:
    append_attempt(root, line)
    done[(line["task"], line["seed"])] = line
    if line["kept"]:
        rate = ""
        if not progress.show_success:
            successes = sum(a["success"] for a in done.values())
            rate = f" | expert success {successes}/{len(done)} attempts ({successes / len(done):.0%})"
        progress.update(line, extra=f"task {line['task']} seed {line['seed']}: {line['steps']} steps{rate}")
    else:
        print(f"  task {line['task']} seed {line['seed']}: expert failed in {line['steps']} steps (not kept)", file=progress.stream)


def _run(jobs, config: CollectConfig, root: str, threads: int, on_line) -> None:
    if config.workers == 1:
        for task, seed in jobs:
            on_line(run_attempt(root, config, task, seed))
        return
    queue = list(jobs)
    with ProcessPoolExecutor(config.workers, mp_context=get_context("spawn"), initializer=_init_worker, initargs=(threads,)) as pool:
        running = {}
        while queue or running:
            while queue and len(running) < config.workers:
                job = queue.pop(0)
                running[pool.submit(run_attempt, root, config, *job)] = job
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                running.pop(future)
                on_line(future.result())


def summarize(root: str | Path, tasks=None) -> dict[int, dict]:
    """Per task: attempts, expert successes and rate, kept episodes, mean steps and frames of kept ones."""
    out: dict[int, dict] = {}
    for line in read_attempts(root):
        if tasks is not None and line["task"] not in tasks:
            continue
        s = out.setdefault(line["task"], {"attempts": 0, "successes": 0, "kept": 0, "frames": 0, "instruction": line["instruction"]})
        s["attempts"] += 1
        s["successes"] += line["success"]
        s["kept"] += line["kept"]
        s["frames"] += line["steps"] if line["kept"] else 0
    for s in out.values():
        s["success_rate"] = s["successes"] / s["attempts"] if s["attempts"] else 0.0
        s["mean_steps"] = s["frames"] / s["kept"] if s["kept"] else 0.0
    return dict(sorted(out.items()))


def summary_table(summary: dict[int, dict], policy_driven: bool = False) -> str:
    """Markdown table of `summarize`; `policy_driven` for DAgger folders, whose success is the policy's."""
    who = "rollout success" if policy_driven else "expert success"
    rows = [f"| task | instruction | attempts | {who} | kept | mean steps | frames |", "|---|---|---|---|---|---|---|"]
    for task, s in summary.items():
        rows.append(f"| {task} | {s['instruction']} | {s['attempts']} | {s['success_rate']:.0%} | {s['kept']} | {s['mean_steps']:.0f} | {s['frames']} |")
    return "\n".join(rows)

