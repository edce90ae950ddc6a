"""Demonstration frames stacked for training, [M, H, W, 3] uint8 per camera: in memory, or memory-mapped.

The OFT recipe's ten tasks are about 15 GB of frames (two cameras). Held in memory they leave a 24 GB machine
nothing beside the training, and the OOM killer picks the training. Memory-mapped from one file per camera,
the pages are the kernel's to drop and read again, and a resumed run reopens the files instead of decoding
every episode anew.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Sequence, TextIO

import numpy as np
import torch

from ..demos.store import read_episode

CAMERAS = {"frames": "third-person", "wrist_frames": "wrist", "twin_frames": "twin-look third-person"}  # Episode attribute: what it shows


def stack_frames(paths: Sequence[Path], lengths: Sequence[int], cameras: Sequence[str], digest: str,
                 cache: str | Path | None = None, stream: TextIO | None = None) -> dict[str, torch.Tensor]:
    """{camera: the frames of every episode in `paths`, in order}, each episode `lengths[i]` frames long.

    With `cache` (a folder), each camera lives in `cache/{camera}-{digest}.npy`, memory-mapped copy-on-write
    (writes stay in memory, the file is never changed); a file of this digest is reopened, one of another is
    replaced. `digest` names the episodes (`data.episodes_digest`), so the same digest is the same frames.
    """
    unknown = sorted(set(cameras) - set(CAMERAS))
    if unknown:
        raise ValueError(f"unknown cameras {unknown}; an episode holds {', '.join(CAMERAS)}")
    if len(paths) != len(lengths):
        raise ValueError(f"{len(paths)} episodes but {len(lengths)} lengths")
    rows = int(sum(lengths))
    files = {} if cache is None else {camera: Path(cache) / f"{camera}-{digest}.npy" for camera in cameras}
    stacked = {camera: _reopen(path, rows) for camera, path in files.items()}
    if all(stacked.get(camera) is not None for camera in cameras):
        return {camera: torch.from_numpy(stacked[camera]) for camera in cameras}
    stream = stream or sys.stderr
    stacked, start, row = {}, time.monotonic(), 0
    for i, (path, steps) in enumerate(zip(paths, lengths)):
        episode = read_episode(path, wrist="wrist_frames" in cameras, twin="twin_frames" in cameras)
        for camera in cameras:
            frames = getattr(episode, camera)
            if frames is None:
                how = ("`ttf-vla demos collect --twin-look`" if camera == "twin_frames"
                       else "this version of `ttf-vla demos collect` (format 2)")
                raise ValueError(f"{path} holds no {CAMERAS[camera]} frames, which this training reads: collect it "
                                 f"again with {how}")
            if frames.shape[0] != steps:
                raise ValueError(f"{path} holds {frames.shape[0]} {CAMERAS[camera]} frames for {steps} actions")
            if camera not in stacked:
                stacked[camera] = _allocate(files.get(camera), (rows, *frames.shape[1:]))
            stacked[camera][row : row + steps] = frames
        row += steps
        if (i + 1) % max(1, len(paths) // 10) == 0 or i + 1 == len(paths):
            elapsed = time.monotonic() - start
            print(f"frames: {i + 1}/{len(paths)} episodes read ({elapsed:.0f} s, about "
                  f"{elapsed / (i + 1) * (len(paths) - i - 1):.0f} s to go)", file=stream, flush=True)
    for camera, path in files.items():
        stacked[camera].flush()
        del stacked[camera]
        partial = path.with_name(path.name + ".partial")
        for stale in path.parent.glob(f"{camera}-*.npy"):
            stale.unlink()  # another digest's frames: a run trains on one set
        partial.replace(path)  # a kill mid-write leaves no file under the final name
        stacked[camera] = _reopen(path, rows)
    return {camera: torch.from_numpy(stacked[camera]) for camera in cameras}


def _allocate(path: Path | None, shape: tuple[int, ...]) -> np.ndarray:
    if path is None:
        return np.empty(shape, dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    return np.lib.format.open_memmap(path.with_name(path.name + ".partial"), mode="w+", dtype=np.uint8, shape=shape)


def _reopen(path: Path | None, rows: int) -> np.memmap | None:
    """The cached frames of `path`, or None when there are none of that many rows."""
    if path is None or not path.is_file():
        return None
    frames = np.load(path, mmap_mode="c")
    return frames if frames.dtype == np.uint8 and frames.ndim == 4 and frames.shape[0] == rows else None
