"""The embedded default model: what commands use when no --checkpoint is given.

It is a small OpenVLA (our architecture, the real checkpoint layout) trained on this kind of machine by
behaviour cloning on scripted libero_object demonstrations; `assets/README.md` says exactly how to
rebuild it, `docs/training.md` what it does and does not do yet.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

DEFAULT_NAME = "libero-object-small"
DEFAULT_CHECKPOINT = Path(__file__).parents[1] / "assets" / DEFAULT_NAME
DEFAULT_LABEL = (
    f"{DEFAULT_NAME} (the embedded default: a 15M-parameter OpenVLA trained on CPU under MuJoCo 3.3.2 by behaviour "
    "cloning on scripted demos and DAgger rollouts, on libero_object tasks 2, 3, 5 and 9, then aligned to MuJoCo 3.17's "
    "look. At baseline, on the first 20 initial states: task 9 in 20 of 20 episodes, task 2 in 19, task 5 in 13, "
    "task 3 in 12: see docs/training.md)"
)
# The embedded OpenVLA-OFT model (`ttf-vla recipe --model oft`), not shipped yet: docs/oft.md.
OFT_NAME = "oft-object-small"
OFT_CHECKPOINT = DEFAULT_CHECKPOINT.parent / OFT_NAME
DEFAULT_TASKS = (2, 3, 5, 9)  # the libero_object tasks it was trained on (train.json)
DEMO_TASK = 9  # the task `make demo` runs (orange juice; solved in 20 of 20 episodes at baseline)
DEMO_INIT = 8  # an initial state where the baseline and `libero` both succeed


# What --checkpoint (and --init, --policy) accept by name instead of a folder.
EMBEDDED_MODELS = {DEFAULT_NAME: DEFAULT_CHECKPOINT, OFT_NAME: OFT_CHECKPOINT}


def embedded_checkpoint(name: str) -> Path:
    """An embedded model's folder by name; a clear error if it is not in this package."""
    if name not in EMBEDDED_MODELS:
        raise ValueError(f"no embedded model named {name!r}; the embedded models: {', '.join(EMBEDDED_MODELS)}")
    folder = EMBEDDED_MODELS[name]
    if not (folder / "config.json").is_file():
        hint = ("it is not shipped yet: `ttf-vla recipe --model oft --ship` builds it (docs/oft.md)" if name == OFT_NAME
                else "reinstall ttf-vla with its package data (pip install -e . from the repository)")
        raise FileNotFoundError(f"the embedded checkpoint {name} is missing from {folder}; {hint}, or pass a checkpoint folder")
    return folder


def default_checkpoint() -> Path:
    """The shipped checkpoint folder; a clear error if the package was installed without it."""
    return embedded_checkpoint(DEFAULT_NAME)


def checkpoint_arg(value: str) -> str:
    """An argparse type: an embedded model's name becomes its folder; anything else is a path, kept as given
    (an existing folder of the same name wins, so no name can hide a user's checkpoint)."""
    if value not in EMBEDDED_MODELS or Path(value).exists():
        return value
    try:
        return str(embedded_checkpoint(value))
    except FileNotFoundError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def checkpoint_or_default(checkpoint: str | None) -> str:
    """The checkpoint given, or the embedded default, named on stderr (so that --json output stays clean)."""
    if checkpoint is not None:
        return checkpoint
    print(f"model: {DEFAULT_LABEL}", file=sys.stderr)
    return str(default_checkpoint())


def recorded_path(path: str | Path, base: str | Path) -> str:
    """How a run records one of its inputs: an embedded model by its name, anything else relative to the run's
    own folder `base`, so that no record names one machine's folders (the weights' fingerprint identifies them)."""
    resolved = Path(path).resolve()
    for name, folder in EMBEDDED_MODELS.items():
        if resolved == folder.resolve():
            return name
    return os.path.relpath(resolved, Path(base).resolve())


def recorded_location(value: str, base: str | Path) -> Path:
    """The folder a recorded input names (`recorded_path`'s inverse; an absolute record, as older runs wrote, too)."""
    if value in EMBEDDED_MODELS:
        return EMBEDDED_MODELS[value].resolve()
    return (Path(base) / value).resolve()
