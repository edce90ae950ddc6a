"""The embedded default model: what commands use when no --checkpoint is given."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from .models.openvla import make_checkpoint

DEFAULT_LABEL = "tiny OpenVLA with RANDOM weights (no checkpoint given): the loop is real, the actions are not"


def cache_dir() -> Path:
    return Path(os.environ.get("TTF_VLA_CACHE", Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ttf-vla"))


def default_checkpoint() -> Path:
    """Build (once) and return the tiny random checkpoint; deterministic, so a cached copy is the same model."""
    path = cache_dir() / "tiny-random-seed0"
    if not (path / "config.json").is_file():
        print(f"building the {DEFAULT_LABEL.split(' (')[0]} at {path}", file=sys.stderr)
        partial = path.with_name(f"{path.name}.partial-{os.getpid()}")
        make_checkpoint(partial, seed=0)
        try:
            partial.replace(path)  # atomic: a killed build never leaves a half checkpoint behind
        except OSError:  # another process finished first
            shutil.rmtree(partial, ignore_errors=True)
    return path
