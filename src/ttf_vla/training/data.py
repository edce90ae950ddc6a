"""Demonstrations as training samples: frames in memory, actions as OpenVLA's normalised action tokens."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from ..demos.store import kept_episodes, read_attempts, read_episode
from ..envs.preprocess import policy_action
from ..models.openvla.actions import ActionTokenizer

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


def load_demos(roots: str | Path | list, unnorm_key: str, tasks: Iterable[int] | None = None) -> DemoData:
    """Every kept episode of one or more demos folders (expert demos, DAgger rollouts), or only those of
    `tasks`, with action statistics computed from all of them under `unnorm_key`."""
    roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
    tasks = None if tasks is None else sorted(set(tasks))
    paths = [p for root in roots for p in kept_episodes(root, tasks)]
    if not paths:
        held = sorted({a["task"] for root in roots for a in read_attempts(root) if a.get("kept")})
        if tasks is not None and held:
            raise ValueError(f"{', '.join(map(str, roots))} hold no kept episodes of tasks {tasks}; they hold tasks {held}")
        raise ValueError(f"{', '.join(map(str, roots))} hold no kept episodes; collect some with `ttf-vla demos collect`")
    frames, actions, prompts, episode_ids, task_ids, instructions = [], [], [], [], [], []
    digest = hashlib.sha256()
    for i, path in enumerate(paths):
        episode = read_episode(path, wrist=False)  # training reads the third-person view alone
        digest.update(f"{path.name}:{path.stat().st_size};".encode())
        if episode.instruction not in instructions:
            instructions.append(episode.instruction)
        frames.append(episode.frames)
        actions.append(policy_action(episode.actions))
        prompts.append(np.full(len(episode.actions), instructions.index(episode.instruction)))
        episode_ids.append(np.full(len(episode.actions), i))
        task_ids.append(np.full(len(episode.actions), episode.task))
    actions_all = np.concatenate(actions)
    stats = {unnorm_key: action_statistics(actions_all, len(paths))}
    tokens = ActionTokenizer().encode(normalize(actions_all, stats[unnorm_key]))
    return DemoData(
        frames=torch.from_numpy(np.concatenate(frames)),
        action_tokens=torch.from_numpy(tokens.astype(np.int64)),
        prompt_index=torch.from_numpy(np.concatenate(prompts)),
        episode_index=torch.from_numpy(np.concatenate(episode_ids)),
        instructions=instructions,
        norm_stats=stats,
        episodes=len(paths),
        digest=digest.hexdigest()[:16],
        task_index=torch.from_numpy(np.concatenate(task_ids)),
    )
