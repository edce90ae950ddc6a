"""The results file: one JSON line per finished episode, flushed as it ends; a restart skips what is there."""

from __future__ import annotations

import json
from pathlib import Path

from ..runs.jsonl import append_line, read_lines

EPISODES_FILE = "episodes.jsonl"
RUN_FILE = "run.json"
LOG_FILE = "eval.log"

# What must not change between a run and its resumption: a different value would mix incomparable episodes.
# `weights` (models.checkpoints.weights_fingerprint) tells a new model shipped under the same path from the old.
PROTOCOL_FIELDS = ("checkpoint", "weights", "protocol", "dtype", "max_steps", "center_crop", "seed", "resolution")


def episode_key(line: dict) -> tuple:
    """(suite, task, init_state, setting, perturb): unperturbed lines carry no `perturb` (it reads as "")."""
    return (line["suite"], line["task"], line["init_state"], line["setting"], line.get("perturb") or "")


class ResultsStore:
    def __init__(self, out_dir: str | Path, read_only: bool = False):
        """`read_only`: look without touching (no folder made, a torn last line left in place, no run.json written)."""
        self.dir = Path(out_dir)
        self.read_only = read_only
        if not read_only:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / EPISODES_FILE
        self.lines = read_lines(self.path, repair=not read_only)

    def done(self) -> set[tuple]:
        return {episode_key(line) for line in self.lines}

    def append(self, line: dict) -> None:
        if self.read_only:
            raise RuntimeError(f"{self.dir}: this store was opened read-only")
        traceback = line.pop("traceback", None)
        append_line(self.path, line)
        self.lines.append(line)
        if traceback:
            self.log(f"episode {episode_key(line)} raised:\n{traceback}")

    def log(self, message: str) -> None:
        with (self.dir / LOG_FILE).open("a", encoding="utf-8") as log:
            log.write(message.rstrip() + "\n")

    def check_protocol(self, run: dict) -> None:
        """Record the run's protocol, or refuse to resume a run whose protocol differs or whose episodes
        ran on another simulator stack (`run["simulator"]`; see `envs.simulator`)."""
        if "simulator" in run:
            self.check_simulator(run["simulator"])
        file = self.dir / RUN_FILE
        if file.is_file():
            previous = json.loads(file.read_text())
            changed = [f for f in PROTOCOL_FIELDS if f in previous and previous[f] != run.get(f)]
            same_weights = previous.get("weights") and previous["weights"] == run.get("weights")  # elsewhere (a clone)
            if same_weights or ("checkpoint" in changed and self._same_folder(previous["checkpoint"], run.get("checkpoint"))):
                changed = [f for f in changed if f != "checkpoint"]
            if changed and self.lines:
                details = ", ".join(f"{f}: {previous[f]!r} -> {run.get(f)!r}" for f in changed)
                if changed == ["weights"]:
                    details += ": the checkpoint's weights changed since (a new model in the same folder?)"
                raise ValueError(
                    f"{self.dir} holds episodes of a run with a different protocol ({details}); use another --out"
                )
        if not self.read_only:
            file.write_text(json.dumps(run, indent=2, sort_keys=True))

    def _same_folder(self, before, now) -> bool:
        """Whether two records of a checkpoint name one folder (absolute as older runs wrote it, or by name or
        relative to the run's folder as `defaults.recorded_path` writes it now)."""
        from ..models.defaults import recorded_location

        return isinstance(before, str) and isinstance(now, str) and recorded_location(before, self.dir) == recorded_location(now, self.dir)

    def check_simulator(self, stack: dict | None) -> None:
        """Refuse to add episodes of `stack` to episodes of another stack (or of an unrecorded one)."""
        from ..envs.simulator import describe_stack

        others = {json.dumps(line.get("simulator"), sort_keys=True) for line in self.lines} - {json.dumps(stack, sort_keys=True)}
        if others:
            found = "; ".join(describe_stack(json.loads(o)) for o in sorted(others))
            raise ValueError(
                f"{self.dir} holds episodes simulated on another stack ({found}); this run is on {describe_stack(stack)}. "
                "One run directory holds one simulator stack, or its paired comparisons would mix simulators: use another --out"
            )
