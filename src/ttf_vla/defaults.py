"""The embedded default model: what commands use when no --checkpoint is given.

It is a small OpenVLA (our architecture, the real checkpoint layout) trained on this kind of machine by
behaviour cloning on scripted libero_object demonstrations; `assets/README.md` says exactly how to
rebuild it, `docs/training.md` what it does and does not do yet.
"""

from __future__ import annotations

from pathlib import Path

DEFAULT_NAME = "libero-object-small"
DEFAULT_CHECKPOINT = Path(__file__).parent / "assets" / DEFAULT_NAME
DEFAULT_LABEL = (
    f"{DEFAULT_NAME} (the embedded default: a 15M-parameter OpenVLA trained on CPU under MuJoCo 3.3.2 by behaviour "
    "cloning on scripted demos and DAgger rollouts, on libero_object tasks 2, 3, 5 and 9. At baseline, on the first "
    "20 initial states: tasks 2 and 9 in 20 of 20 episodes, task 5 in 19, task 3 in 8: see docs/training.md)"
)
# The embedded OpenVLA-OFT model (`ttf-vla recipe --model oft`), not shipped yet: docs/oft.md.
OFT_NAME = "oft-object-small"
OFT_CHECKPOINT = DEFAULT_CHECKPOINT.parent / OFT_NAME
DEFAULT_TASKS = (2, 3, 5, 9)  # the libero_object tasks it was trained on (train.json)
DEMO_TASK = 9  # the task `make demo` runs (orange juice; solved in 20 of 20 episodes at baseline)
DEMO_INIT = 8  # an initial state where the baseline and `libero` both succeed


def default_checkpoint() -> Path:
    """The shipped checkpoint folder; a clear error if the package was installed without it."""
    if not (DEFAULT_CHECKPOINT / "config.json").is_file():
        raise FileNotFoundError(
            f"the embedded checkpoint is missing from {DEFAULT_CHECKPOINT}; reinstall ttf-vla with its package data "
            "(pip install -e . from the repository) or pass --checkpoint"
        )
    return DEFAULT_CHECKPOINT
