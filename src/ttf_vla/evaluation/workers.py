"""What every worker process shares (evaluation and demo collection pools). No heavy imports here:
expert-only collection workers never load torch."""

from __future__ import annotations


def first_line(error: BaseException) -> str:
    """An exception as an episode line's `error`: its type and the first line of its message."""
    return f"{type(error).__name__}: {error}".splitlines()[0][:500]
