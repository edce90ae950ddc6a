"""What an evaluation worker's exception becomes in its episode line. No heavy imports here."""

from __future__ import annotations


def first_line(error: BaseException) -> str:
    """An exception as an episode line's `error`: its type and the first line of its message."""
    return f"{type(error).__name__}: {error}".splitlines()[0][:500]
