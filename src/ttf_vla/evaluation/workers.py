"""What every worker process does first (evaluation and demo collection pools). No heavy imports here:
expert-only collection workers never load torch."""

from __future__ import annotations

import sys


def die_with_parent() -> None:
    """Linux: this process gets SIGTERM when the one that started it dies. Killing a run (kill, a cut-off
    session) then stops its workers too, instead of leaving them stepping episodes nobody records."""
    if sys.platform.startswith("linux"):
        import ctypes
        import multiprocessing
        import os
        import signal

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        parent = multiprocessing.parent_process()
        if parent is not None and os.getppid() != parent.pid:  # it died before the line above
            os.kill(os.getpid(), signal.SIGTERM)


def first_line(error: BaseException) -> str:
    """An exception as an episode line's `error`: its type and the first line of its message."""
    return f"{type(error).__name__}: {error}".splitlines()[0][:500]
