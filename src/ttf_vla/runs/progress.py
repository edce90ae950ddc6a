"""A progress line on stderr: episodes done, success so far, errors, ETA."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, total: int, done: int = 0, successes: int = 0, errors: int = 0, stream: TextIO | None = None,
                 show_success: bool = True):
        self.total, self.done, self.successes, self.errors = total, done, successes, errors
        self.show_success = show_success  # off where every counted item succeeds by construction
        self.resumed = done
        self.stream = stream or sys.stderr
        self.start = time.monotonic()
        self.tty = getattr(self.stream, "isatty", lambda: False)()

    def update(self, result: dict, extra: str = "") -> None:
        self.done += 1
        self.successes += bool(result.get("success"))
        self.errors += result.get("error") is not None
        self.render(extra)

    def render(self, extra: str = "") -> None:
        print(("\r" if self.tty else "") + self.line(extra), end="" if self.tty else "\n", file=self.stream, flush=True)

    def line(self, extra: str = "") -> str:
        elapsed = time.monotonic() - self.start
        ran = self.done - self.resumed
        finished = self.done - self.errors
        rate = f"{self.successes}/{finished} ({self.successes / finished:.1%})" if finished else "-"
        eta = duration(elapsed / ran * (self.total - self.done)) if ran else "?"
        per_hour = f"{ran / elapsed * 3600:.0f}/h" if ran and elapsed > 0 else "-"
        errors = f" | ERRORS {self.errors}" if self.errors else ""
        success = f" success {rate}" if self.show_success else ""
        return f"[{self.done}/{self.total}]{success}{errors} | {per_hour} | ETA {eta}{' | ' + extra if extra else ''}"

    def close(self) -> None:
        if self.tty:
            print(file=self.stream)


def duration(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"
