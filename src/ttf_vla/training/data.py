"""Demonstrations as training samples: frames (`frames.stack_frames`), actions as OpenVLA's normalised action tokens."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, TextIO

import numpy as np
import torch

from ..demos.store import Episode, kept_episodes, read_attempts, read_episode, read_manifest
from ..envs.preprocess import policy_action
from ..envs.simulator import BENCHMARK_STACK, SimulatorDrift, stack_drift
from ..models.openvla.actions import ActionTokenizer
from .frames import stack_frames

# OpenVLA's RLDS normalisation: the gripper is not normalised, the rest maps [q01, q99] onto [-1, 1].
ACTION_MASK = [True] * 6 + [False]
EPSILON = 1e-8


def action_statistics(actions: np.ndarray, num_trajectories: int) -> dict:
    """`dataset_statistics.json` entry for OpenVLA-convention actions [M, 7]."""
    a = np.asarray(actions, dtype=np.float64)
    return {
        "action": {
            "mean": a.mean(0).tolist(),
            "std": a.std(0).tolist(),
            "max": a.max(0).tolist(),
            "min": a.min(0).tolist(),
            "q01": np.quantile(a, 0.01, axis=0).tolist(),
            "q99": np.quantile(a, 0.99, axis=0).tolist(),
            "mask": list(ACTION_MASK),
        },
        "num_transitions": int(a.shape[0]),
        "num_trajectories": int(num_trajectories),
    }


def normalize(actions: np.ndarray, stats: dict) -> np.ndarray:
    """The inverse of `actions.unnormalize`, clipped to [-1, 1] as OpenVLA's data pipeline does."""
    s = stats["action"]
    low, high = np.asarray(s["q01"]), np.asarray(s["q99"])
    mask = np.asarray(s["mask"], dtype=bool)
    scaled = np.clip(2 * (actions - low) / (high - low + EPSILON) - 1, -1, 1)
    return np.where(mask, scaled, actions)


@dataclass
class DemoData:
    frames: torch.Tensor  # [M, H, W, 3] uint8
    action_tokens: torch.Tensor  # [M, 7] int64
    prompt_index: torch.Tensor  # [M] index into instructions
    episode_index: torch.Tensor  # [M]
    instructions: list[str]
    norm_stats: dict  # {unnorm_key: statistics}
    episodes: int
    digest: str  # of the episode files' names and sizes: resuming on other data is refused
    task_index: torch.Tensor | None = None  # [M] the LIBERO task of each sample

    def __len__(self) -> int:
        return self.frames.shape[0]


def select_sources(roots: list, task_folders: dict[int, set[str]]) -> dict[int, set[Path]]:
    """{task: the roots it may come from}, for `task_folders` naming roots by their last path component
    (e.g. {3: {"demos-bbq"}}: the bbq sauce's episodes come from that folder alone)."""
    by_name: dict[str, list[Path]] = {}
    for root in roots:
        by_name.setdefault(Path(root).name, []).append(Path(root))
    sources = {}
    for task, names in task_folders.items():
        unknown = sorted(n for n in names if n not in by_name)
        if unknown:
            raise ValueError(f"task_folders names {', '.join(unknown)} for task {task}, which is not among the demos "
                             f"folders ({', '.join(sorted(by_name))}); name them by their last path component")
        twice = sorted(n for n in names if len(by_name[n]) > 1)
        if twice:
            raise ValueError(f"task_folders names {', '.join(twice)}, but several demos folders end in that name; "
                             f"give them distinct names")
        sources[task] = {root for n in names for root in by_name[n]}
    return sources


def select_episodes(roots: list, tasks: Iterable[int] | None = None,
                    task_folders: dict[int, set[str]] | None = None) -> list[tuple[Path, Path]]:
    """(folder, episode file) of every kept episode to train on, in the trainer's order (folder by folder,
    then task and seed): those of `tasks` (None = all), a task named in `task_folders` from its named
    folders alone (select_sources)."""
    tasks = None if tasks is None else sorted(set(tasks))
    sources = select_sources(roots, task_folders or {})
    kept_tasks = [(Path(root), {a["task"] for a in read_attempts(root) if a.get("kept")}) for root in roots]
    held = dict(kept_tasks)
    chosen = [(root, p) for root, kept in kept_tasks
              for p in kept_episodes(root, [t for t in (kept if tasks is None else tasks) if root in sources.get(t, {root})])]
    for task, allowed in sources.items():
        if (tasks is None or task in tasks) and not any(task in held[root] for root in allowed):
            raise ValueError(f"task_folders takes task {task} from {', '.join(sorted(r.name for r in allowed))}, "
                             f"which hold no kept episode of it")
    if not chosen:
        every = sorted(set().union(*held.values()))
        if tasks is not None and every:
            raise ValueError(f"{', '.join(map(str, roots))} hold no kept episodes of tasks {tasks}; they hold tasks {every}")
        raise ValueError(f"{', '.join(map(str, roots))} hold no kept episodes; collect some with `ttf-vla demos collect`")
    return chosen


def demo_simulators(roots: list) -> dict[str, dict | None]:
    """{folder: the simulator stack its demos.json records}; None for a folder collected before collections
    recorded it."""
    return {str(root): read_manifest(root).get("simulator") for root in roots}


def check_demo_simulators(roots: list, allow_drift: bool = False) -> tuple[dict[str, dict | None], list[str]]:
    """The stacks `roots` were collected on, and a warning per folder that records none; raises
    `SimulatorDrift` for folders collected on a stack that is not the benchmark's, unless `allow_drift`: a
    policy learns the look of the renderer it was shown (docs/simulator.md)."""
    stacks = demo_simulators(roots)
    drifted = {root: stack for root, stack in stacks.items() if stack is not None and stack_drift(stack)}
    if drifted and not allow_drift:
        listed = "; ".join(f"{root} ({', '.join(stack_drift(stack))})" for root, stack in drifted.items())
        expected = ", ".join(f"{name} {version}" for name, version in BENCHMARK_STACK.items())
        raise SimulatorDrift(
            f"these demos were collected on a simulator stack that is not the LIBERO benchmark's ({expected}): "
            f"{listed}. A model trained on them learns that renderer's look and is evaluated on the benchmark's; "
            "recollect them on the benchmark's stack, or pass --allow-sim-drift to train on them anyway "
            "(train.json records every folder's stack)")
    warnings = [f"warning: {root} records no simulator stack (collected before demos.json recorded it); "
                f"it cannot be vouched for" for root, stack in stacks.items() if stack is None]
    return stacks, warnings


def episodes_digest(paths: Iterable[Path]) -> str:
    """Of the episode files' names and sizes, in order: what a resumed run must train on again."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(f"{path.name}:{path.stat().st_size};".encode())
    return digest.hexdigest()[:16]


def demo_roots(demos: str | Path | Iterable) -> list:
    """One demonstration folder or several, as a list."""
    return [demos] if isinstance(demos, (str, Path)) else list(demos)


def read_labels(roots: str | Path | list, tasks: Iterable[int] | None = None,
                task_folders: dict[int, set[str]] | None = None) -> tuple[list[Path], list[Episode], list[str], str]:
    """The episodes to train on (select_episodes), their labels read without frames (the frames follow, into
    their rows: `frames.stack_frames`), their instructions in order of first appearance, and their digest."""
    paths = [p for _, p in select_episodes(demo_roots(roots), tasks, task_folders)]
    episodes = [read_episode(path, frames=False) for path in paths]
    return paths, episodes, list(dict.fromkeys(e.instruction for e in episodes)), episodes_digest(paths)


def column(values) -> torch.Tensor:
    """Per-episode arrays as one tensor of rows."""
    return torch.from_numpy(np.concatenate(values))


def row_indices(episodes: list[Episode], instructions: list[str]) -> dict[str, torch.Tensor]:
    """Each row's instruction, episode and LIBERO task, as the data classes' fields of those names."""
    return {
        "prompt_index": column([np.full(len(e.actions), instructions.index(e.instruction)) for e in episodes]),
        "episode_index": column([np.full(len(e.actions), i) for i, e in enumerate(episodes)]),
        "task_index": column([np.full(len(e.actions), e.task) for e in episodes]),
    }


def load_demos(roots: str | Path | list, unnorm_key: str, tasks: Iterable[int] | None = None,
               task_folders: dict[int, set[str]] | None = None, cache: str | Path | None = None,
               stream: TextIO | None = None) -> DemoData:
    """Every kept episode of one or more demos folders (expert demos, DAgger rollouts), or only those of
    `tasks`, with action statistics computed from all of them under `unnorm_key`. `task_folders` takes a
    task's episodes from the named folders alone (select_sources): data collected with another expert
    replaces the old without copying folders. The third-person frames alone, memory-mapped under `cache` if
    given (`frames.stack_frames`)."""
    paths, episodes, instructions, digest = read_labels(roots, tasks, task_folders)
    actions = [policy_action(e.actions) for e in episodes]
    actions_all = np.concatenate(actions)
    stats = {unnorm_key: action_statistics(actions_all, len(paths))}
    tokens = ActionTokenizer().encode(normalize(actions_all, stats[unnorm_key]))
    return DemoData(
        frames=stack_frames(paths, [len(a) for a in actions], ("frames",), digest, cache, stream)["frames"],
        action_tokens=torch.from_numpy(tokens.astype(np.int64)),
        instructions=instructions,
        norm_stats=stats,
        episodes=len(paths),
        digest=digest,
        **row_indices(episodes, instructions),
    )
