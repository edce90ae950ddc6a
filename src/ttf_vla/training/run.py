"""`train`: one training run of either architecture, skipped when the same run already finished."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..processes import exclusive
from .oft import OFTTrainer
from .trainer import TrainConfig, Trainer, finished_run


def train(demos: str | Path | list, out: str | Path, config: TrainConfig, max_minutes: float | None = None, stream=None,
          allow_sim_drift: bool = False) -> dict:
    """Train `config` on `demos` into `out`, or resume it there; demos collected on another simulator stack
    than the benchmark's are refused unless `allow_sim_drift`."""
    started = time.monotonic()  # --max-minutes counts the data loading too
    done = finished_run(demos, out, config)
    if done is not None:
        print(f"{out} is already trained to step {done['step']} on these demonstrations", file=stream or sys.stderr)
        return done
    trainer = OFTTrainer if config.arch == "oft" else Trainer
    with exclusive(out, "ttf-vla train"):
        return trainer(demos, out, config, stream, allow_sim_drift).train(max_minutes, started)
