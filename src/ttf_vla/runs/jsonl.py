"""Append-only JSON-lines files (episodes, collection attempts, training logs) that survive a kill mid-write."""

from __future__ import annotations

import json
import os
from pathlib import Path


def append_line(path: Path, line: dict) -> None:
    """One record, on disk when this returns."""
    with Path(path).open("a", encoding="utf-8") as f:
        f.write(json.dumps(line, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_lines(path: str | Path, repair: bool = True) -> list[dict]:
    """Parse a JSONL file. A partial last line (a run killed mid-write) is dropped, and with `repair`
    cut from the file, so the next append starts on a clean line instead of gluing onto the torn one."""
    path = Path(path)
    if not path.is_file():
        return []
    data = path.read_bytes()
    complete = data.rfind(b"\n") + 1
    tail = data[complete:]
    if tail.strip():
        try:
            json.loads(tail)
            complete = len(data)  # a whole record that only lacks its newline
        except json.JSONDecodeError:
            pass
    if repair and (complete < len(data) or not data[:complete].endswith(b"\n")):
        with path.open("r+b") as f:
            f.truncate(complete)
            if complete and not data[:complete].endswith(b"\n"):
                f.seek(0, os.SEEK_END)
                f.write(b"\n")
    lines = []
    for number, text in enumerate(data[:complete].decode("utf-8").splitlines(), start=1):
        if text.strip():
            try:
                lines.append(json.loads(text))
            except json.JSONDecodeError:
                raise ValueError(f"{path}:{number} is not valid JSON") from None
    return lines
