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
    f"{DEFAULT_NAME} (the embedded default: a 15M-parameter OpenVLA trained on CPU by behaviour cloning on scripted "
    "demos and DAgger rollouts of libero_object tasks 0, 2 and 7; in closed loop it solves task 2 most of the time "
    "and not yet tasks 0 and 7: see docs/training.md)"
)
DEFAULT_TASKS = (0, 2, 7)  # the libero_object tasks it was trained on
DEMO_TASK = 2  # the task `make demo` runs: the one the embedded model solves (salad dressing)
# Its initial state 1: baseline and TTF both succeeded there in the evaluation. On state 0 only TTF did, and
# one such episode would read as an effect of TTF that 36 episodes do not show (README results).
DEMO_INIT = 1


def default_checkpoint() -> Path:
    """The shipped checkpoint folder; a clear error if the package was installed without it."""
    if not (DEFAULT_CHECKPOINT / "config.json").is_file():
        raise FileNotFoundError(
            f"the embedded checkpoint is missing from {DEFAULT_CHECKPOINT}; reinstall ttf-vla with its package data "
            "(pip install -e . from the repository) or pass --checkpoint"
        )
    return DEFAULT_CHECKPOINT
