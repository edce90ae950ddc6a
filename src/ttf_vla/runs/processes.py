"""Process hygiene shared by the long commands: children that die with their parent, and one writer per
output folder. No heavy imports here: expert-only collection workers never load torch."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from pathlib import Path

LOCK_FILE = ".lock"


def die_with_parent(parent_pid: int | None = None) -> None:
    """Linux: this process gets SIGTERM when the one that started it dies. Killing a run (kill -9, a cut-off
    session) then stops its workers and stages too, instead of leaving them writing results nobody records.
    `parent_pid` is the parent's pid for a process that is not a multiprocessing child (a subprocess)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if parent_pid is None:
        import multiprocessing

        parent = multiprocessing.parent_process()
        parent_pid = None if parent is None else parent.pid
    if parent_pid is not None and os.getppid() != parent_pid:  # it died before the line above
        os.kill(os.getpid(), signal.SIGTERM)


class FolderInUse(RuntimeError):
    pass


@contextlib.contextmanager
def exclusive(folder: str | Path, command: str):
    """Hold `folder`'s lock while `command` writes there: a second writer (a rerun while the first still runs,
    or a stage a killed recipe left behind) is refused instead of interleaving results. The kernel drops the
    lock when its holder dies, however it dies, so a stale lock file never blocks a resume. A command that
    fails before writing anything leaves no folder behind."""
    import fcntl

    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            raise FolderInUse(f"{folder} is in use: {holder} is writing there. Wait for it to finish or stop it "
                              f"(kill that pid), then rerun; a rerun resumes where it stopped") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{command} (pid {os.getpid()})".encode(), 0)
        yield
    except BaseException:
        if created and [p.name for p in folder.iterdir()] == [LOCK_FILE]:
            path.unlink()
            folder.rmdir()
        raise
    finally:
        os.close(fd)  # releases the lock
