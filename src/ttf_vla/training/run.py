"""`train`: one training run of either architecture, skipped when the same run already finished."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..runs.processes import exclusive
from .align import AlignTrainer
from .oft import OFTTrainer
from .trainer import STATE_FILE, TrainConfig, Trainer, check_resumable, finished_run, selected_digest


def train(demos: str | Path | list, out: str | Path, config: TrainConfig, max_minutes: float | None = None, stream=None,
          allow_sim_drift: bool = False) -> dict:
    """Train `config` on `demos` into `out`, or resume it there; demos collected on another simulator stack
    than the benchmark's are refused unless `allow_sim_drift`."""
    started = time.monotonic()  # --max-minutes counts the data loading too
    done = finished_run(demos, out, config)
    if done is not None:
        print(f"{out} is already trained to step {done['step']} on these demonstrations", file=stream or sys.stderr)
        return done
    trainer = OFTTrainer if config.arch == "oft" else AlignTrainer if config.align_to else Trainer
    with exclusive(out, "ttf-vla train"):
        return trainer(demos, out, config, stream, allow_sim_drift).train(max_minutes, started)


def dry_run(demos: str | Path | list, out: str | Path, config: TrainConfig) -> str:
    """What `train` would do, checked as a resume checks (settings, episodes), without reading frames or writing:
    skip a finished run, resume a saved one at its step, or start."""
    import torch

    done = finished_run(demos, out, config)
    if done is not None:
        return f"{out}: done, trained to step {done['step']} on these demonstrations"
    state_file = Path(out) / STATE_FILE
    if not state_file.is_file():
        start = f"from {config.init}" if config.init else "from random weights"
        return f"{out}: not started; {config.steps} steps to train {start}"
    state = torch.load(state_file, map_location="cpu", weights_only=False, mmap=True)  # mmap: the step, not the weights
    check_resumable(Path(out), state, config, selected_digest(demos, config))
    return f"{out}: saved at step {state['step']} of {config.steps}; {config.steps - state['step']} steps to go (rerun to resume)"
