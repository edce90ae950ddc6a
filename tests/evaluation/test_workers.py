import os
import subprocess
import sys
import textwrap
import time

import pytest

PARENT = textwrap.dedent("""
    import multiprocessing, os, signal, sys, time
    from ttf_vla.evaluation.workers import die_with_parent

    def child(ready):
        die_with_parent()
        ready.set()
        time.sleep(60)

    if __name__ == "__main__":
        context = multiprocessing.get_context("spawn")
        ready = context.Event()
        p = context.Process(target=child, args=(ready,))
        p.start()
        assert ready.wait(60)
        print(p.pid, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)  # no cleanup: as when a run is killed
""")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has already exited
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_worker_dies_when_its_parent_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    out = tmp_path / "pid"
    with out.open("w") as f:  # a file, not a pipe: a surviving child would hold a pipe open
        subprocess.run([sys.executable, str(script)], stdout=f, timeout=120)
    child = int(out.read_text().split()[0])
    deadline = time.monotonic() + 10
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = _alive(child)
    if alive:
        os.kill(child, 9)
    assert not alive, "the worker outlived its killed parent"
