"""Demonstrations on disk: one compressed `.npz` per kept episode, and one JSON line per attempt.

    DIR/demos.json          what the set is (suite, frame view, action convention)
    DIR/attempts.jsonl      every attempt, kept or not, written as it ends (a restart skips these)
    DIR/episodes/*.npz      frames [T, 224, 224, 3] uint8 (the policy's view before the centre crop),
                            actions [T, 7] float32 (LIBERO convention: gripper -1 open, +1 close),
                            and from format 2 on wrist_frames [T, 224, 224, 3] uint8 (the wrist camera, the
                            same preprocessing) and proprio [T, 8] float32 (eef position, axis-angle, fingers);
                            with a twin look (`demos collect --twin-look`), twin_frames [T, 224, 224, 3] uint8:
                            the third-person frames again, from the same states, in that look (`envs.looks`)
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from ..runs.jsonl import append_line, read_lines

MANIFEST_FILE = "demos.json"
ATTEMPTS_FILE = "attempts.jsonl"
EPISODES_DIR = "episodes"
FORMAT = 2  # 2: wrist frames and proprio in every episode
PROPRIO_DIM = 8


@dataclass
class Episode:
    frames: np.ndarray | None  # [T, H, W, 3] uint8; None when read without frames
    actions: np.ndarray  # [T, 7] float32, LIBERO convention
    instruction: str
    task: int
    seed: int
    wrist_frames: np.ndarray | None = None  # [T, H, W, 3] uint8; None in format-1 folders
    proprio: np.ndarray | None = None  # [T, 8] float32; None in format-1 folders
    twin_frames: np.ndarray | None = None  # [T, H, W, 3] uint8, the frames in the folder's twin look; None without one


def episode_file(root: str | Path, task: int, seed: int) -> Path:
    return Path(root) / EPISODES_DIR / f"task{task:02d}_seed{seed:06d}.npz"


def write_episode(root: str | Path, episode: Episode) -> Path:
    """Atomic: a killed write leaves no half file under the final name."""
    path = episode_file(root, episode.task, episode.seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.stem}.partial-{os.getpid()}.npz")
    extra = {}
    if episode.wrist_frames is not None:
        extra["wrist_frames"] = np.ascontiguousarray(episode.wrist_frames, dtype=np.uint8)
    if episode.proprio is not None:
        extra["proprio"] = np.asarray(episode.proprio, dtype=np.float32)
    if episode.twin_frames is not None:
        extra["twin_frames"] = np.ascontiguousarray(episode.twin_frames, dtype=np.uint8)
    np.savez_compressed(
        partial,
        frames=np.ascontiguousarray(episode.frames, dtype=np.uint8),
        actions=np.asarray(episode.actions, dtype=np.float32),
        instruction=np.array(episode.instruction),
        task=np.array(episode.task),
        seed=np.array(episode.seed),
        **extra,
    )
    partial.replace(path)
    return path


def read_episode(path: str | Path, wrist: bool = True, frames: bool = True, twin: bool = True) -> Episode:
    """One stored episode; `wrist=False` leaves the wrist frames unread (they double the memory), `twin=False` the
    twin-look frames, `frames=False` every frame (all are None then: the labels alone, for a first pass over
    many episodes)."""
    with np.load(path) as data:
        missing = {"frames", "actions", "instruction", "task", "seed"} - set(data.files)
        if missing:
            raise ValueError(f"{path} is not a demo episode: missing {', '.join(sorted(missing))}")
        episode = Episode(data["frames"] if frames else None, data["actions"], str(data["instruction"]), int(data["task"]),
                          int(data["seed"]),
                          wrist_frames=data["wrist_frames"] if frames and wrist and "wrist_frames" in data.files else None,
                          proprio=data["proprio"] if "proprio" in data.files else None,
                          twin_frames=data["twin_frames"] if frames and twin and "twin_frames" in data.files else None)
    if episode.frames is None:
        steps = episode.actions.shape[0]
        if episode.actions.ndim != 2 or episode.actions.shape[1] != 7:
            raise ValueError(f"{path}: actions must be [T, 7], got {episode.actions.shape}")
        if episode.proprio is not None and episode.proprio.shape != (steps, PROPRIO_DIM):
            raise ValueError(f"{path}: proprio must be [T, {PROPRIO_DIM}] for {steps} actions, got {episode.proprio.shape}")
        return episode
    steps = episode.frames.shape[0]
    if episode.frames.ndim != 4 or episode.frames.shape[-1] != 3 or episode.frames.dtype != np.uint8:
        raise ValueError(f"{path}: frames must be [T, H, W, 3] uint8, got {episode.frames.shape} {episode.frames.dtype}")
    if episode.actions.shape != (steps, 7):
        raise ValueError(f"{path}: actions must be [T, 7] for {steps} frames, got {episode.actions.shape}")
    for name in ("wrist_frames", "twin_frames"):
        other = getattr(episode, name)
        if other is not None and (other.shape != episode.frames.shape or other.dtype != np.uint8):
            raise ValueError(f"{path}: {name} must be {list(episode.frames.shape)} uint8 like frames, got "
                             f"{list(other.shape)} {other.dtype}")
    if episode.proprio is not None and episode.proprio.shape != (steps, PROPRIO_DIM):
        raise ValueError(f"{path}: proprio must be [T, {PROPRIO_DIM}] for {steps} frames, got {episode.proprio.shape}")
    return episode


def read_attempts(root: str | Path) -> list[dict]:
    """Every complete attempt line; a torn last line (a kill mid-write) is dropped and cut from the file."""
    return read_lines(Path(root) / ATTEMPTS_FILE)


def append_attempt(root: str | Path, line: dict) -> None:
    append_line(Path(root) / ATTEMPTS_FILE, line)


def parse_task_indices(text: str) -> tuple[int, ...]:
    """`--tasks` of `demos collect` and `train`: comma-separated task indices, at least one."""
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--tasks takes comma-separated task indices such as 0,1,2; got {text!r}") from None
    if not values:
        raise ValueError("--tasks needs at least one task index")
    return values


def read_manifest(root: str | Path) -> dict:
    """`root`'s demos.json; a folder without one is not a demos folder."""
    path = Path(root) / MANIFEST_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{root} is not a demos folder: {MANIFEST_FILE} is missing (make one with `ttf-vla demos collect`)")
    return json.loads(path.read_text())


def kept_episodes(root: str | Path, tasks: Iterable[int] | None = None) -> list[Path]:
    """The kept episodes that the attempts file vouches for, in (task, seed) order; only those of `tasks` if given."""
    root = Path(root)
    read_manifest(root)
    wanted = None if tasks is None else set(tasks)
    paths = sorted({episode_file(root, a["task"], a["seed"]) for a in read_attempts(root)
                    if a.get("kept") and (wanted is None or a["task"] in wanted)})
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} kept episodes are missing from {root / EPISODES_DIR}, e.g. {missing[0].name}")
    return paths
