import os
import subprocess
import sys
import textwrap
import time

import pytest

from ttf_vla.runs.processes import FolderInUse, exclusive

LINUX = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")

# A parent that starts a child, prints its pid and is killed without any cleanup, as when a run is killed.
MULTIPROCESSING_PARENT = textwrap.dedent("""
    import multiprocessing, os, signal, sys, time
    from ttf_vla.runs.processes import die_with_parent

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
        os.kill(os.getpid(), signal.SIGKILL)
""")

# The recipe's way: a stage is a subprocess, not a multiprocessing child.
SUBPROCESS_PARENT = textwrap.dedent("""
    import os, signal, subprocess, sys, time
    from ttf_vla.training.recipe import stage_process

    child = stage_process([sys.executable, "-c", "import time; print('up', flush=True); time.sleep(60)"],
                          stdout=subprocess.PIPE)
    assert child.stdout.readline().strip() == b"up"
    print(child.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has already exited
    except FileNotFoundError:
        return False


def _child_outlives_killed_parent(tmp_path, parent_source: str) -> bool:
    script = tmp_path / "parent.py"
    script.write_text(parent_source)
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
    return alive


@LINUX
def test_a_worker_dies_when_its_parent_is_killed(tmp_path):
    assert not _child_outlives_killed_parent(tmp_path, MULTIPROCESSING_PARENT), "the worker outlived its killed parent"


@LINUX
def test_a_recipe_stage_dies_when_the_recipe_is_killed(tmp_path):
    assert not _child_outlives_killed_parent(tmp_path, SUBPROCESS_PARENT), "the stage outlived its killed recipe"


def test_a_second_writer_is_refused_and_the_lock_goes_with_its_holder(tmp_path):
    with exclusive(tmp_path / "run", "ttf-vla train"):
        with pytest.raises(FolderInUse, match=rf"run is in use: ttf-vla train \(pid {os.getpid()}\) is writing there"):
            with exclusive(tmp_path / "run", "ttf-vla train"):
                pass
    with exclusive(tmp_path / "run", "ttf-vla eval libero"):  # released on exit
        pass
    # A holder killed with SIGKILL leaves its lock file, but not its lock.
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from ttf_vla.runs.processes import exclusive
        with exclusive({str(tmp_path / "other")!r}, "ttf-vla demos collect"):
            print("locked", flush=True)
            time.sleep(60)
    """)], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"locked"
        with pytest.raises(FolderInUse, match=rf"ttf-vla demos collect \(pid {holder.pid}\)"):
            with exclusive(tmp_path / "other", "ttf-vla train"):
                pass
    finally:
        holder.kill()
        holder.wait()
    with exclusive(tmp_path / "other", "ttf-vla train"):
        assert (tmp_path / "other" / ".lock").read_text() == f"ttf-vla train (pid {os.getpid()})"


def test_a_command_that_fails_before_writing_leaves_no_folder(tmp_path):
    with pytest.raises(ValueError, match="bad demos"):
        with exclusive(tmp_path / "new", "ttf-vla train"):
            raise ValueError("bad demos")
    assert not (tmp_path / "new").exists()
    (tmp_path / "old").mkdir()
    with pytest.raises(ValueError):
        with exclusive(tmp_path / "old", "ttf-vla train"):
            raise ValueError("bad demos")
    assert (tmp_path / "old").is_dir()  # a folder the command did not make stays
