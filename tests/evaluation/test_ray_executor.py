"""The Ray executor on a local Ray instance bound to 127.0.0.1, started and stopped by each test.

Every test runs under a hard time limit (SIGALRM) and checks afterwards that no process of its Ray
instance is left (each process the test starts carries a marker in its environment); a leftover is
killed by its pid and fails the test.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from functools import partial
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from ttf_vla.evaluation.episode import EpisodeSpec, ModelSource  # noqa: E402
from ttf_vla.evaluation.local import run_local  # noqa: E402
from ttf_vla.evaluation.ray_executor import RayExecutor  # noqa: E402

import fake_env  # noqa: E402
from fake_env import StepEnv, comparable, recorded_actions, specs_for  # noqa: E402

# Actors unpickle the env factories: send the modules' classes by value (workers cannot import them).
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
ray.cloudpickle.register_pickle_by_value(fake_env)

# Hang guards, not timings: sized for a loaded 2-core machine (a busy one took over 60 s to start an actor).
START_S = 180
LIMIT_S = 3 * START_S
MARKER = "TTF_VLA_RAY_TEST"


def _marked_processes(token: str) -> dict[int, str]:
    found = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            environ = Path(f"/proc/{pid}/environ").read_bytes()
            name = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
        except OSError:
            continue
        if f"{MARKER}={token}".encode() in environ.split(b"\0") and int(pid) != os.getpid():
            found[int(pid)] = name
    return found


def _stop(pids) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.fixture(autouse=True)
def bounded_and_leak_free(monkeypatch):
    """A hard time limit, then: Ray shut down and every process the test's Ray instance started gone."""
    token = uuid.uuid4().hex
    monkeypatch.setenv(MARKER, token)  # inherited by Ray's processes, which the test starts

    def expire(signum, frame):
        raise TimeoutError(f"a Ray test ran over {LIMIT_S} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(LIMIT_S)
    try:
        yield token
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        if ray.is_initialized():
            ray.shutdown()
            pytest.fail("the test left Ray initialised")
        deadline = time.monotonic() + 15
        while (left := _marked_processes(token)) and time.monotonic() < deadline:
            time.sleep(0.2)
        _stop(left)
        assert not left, f"processes left running: {left}"


def without_timings(value):
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if not k.endswith(("_ms_per_step", "_ms_per_query", "_episode_s", "_tail_ms"))}
    return value


@pytest.fixture
def source(tiny_checkpoint_dir):
    return ModelSource(str(tiny_checkpoint_dir))


def test_ray_and_local_give_the_same_lines(source, tmp_path):
    # The tiny random model's actions hardly depend on the frame; the action statistics (unnorm key) make
    # the two initial states' actions differ, so a mix-up between episodes would show.
    keys = ("libero_object_no_noops", "libero_spatial_no_noops")
    specs = [EpisodeSpec("libero_object", 0, i, s, 4, key) for i, key in enumerate(keys) for s in ("off", "libero", "libero:K=2")]
    for name in ("local", "ray"):
        (tmp_path / name).mkdir()
    local, remote = [], []
    run_local(specs, source, 1, local.append, env_factory=partial(StepEnv, record=tmp_path / "local"))
    executor = RayExecutor(start_timeout_s=START_S)
    executor(specs, source, 2, remote.append, env_factory=partial(StepEnv, record=tmp_path / "ray"))
    assert len(remote) == len(specs)
    assert comparable(remote) == comparable(local)
    assert all(l["error"] is None and l["steps"] == 4 for l in remote)
    assert len({l["worker"] for l in remote}) == 2  # both actors ran episodes
    actions = recorded_actions(tmp_path / "ray")
    assert actions == recorded_actions(tmp_path / "local")
    assert len(actions[("task0", "init0")]) == 3 and actions[("task0", "init0")] != actions[("task0", "init1")]
    assert executor.describe() == "actors 0/2 alive"  # all stopped


def test_an_actor_killed_mid_episode_is_replaced_and_nothing_is_lost(source, tmp_path, bounded_and_leak_free):
    specs = specs_for(inits=(0, 1, 2))

    def kill_the_hung_actor():
        pid_file = tmp_path / "hung.pid"
        deadline = time.monotonic() + START_S
        while not pid_file.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        if pid_file.exists():
            os.kill(int(pid_file.read_text()), signal.SIGKILL)

    killer = threading.Thread(target=kill_the_hung_actor, daemon=True)
    killer.start()
    lines, progress = [], []
    executor = RayExecutor(start_timeout_s=START_S)

    def on_result(line):
        lines.append(line)
        progress.append(executor.describe())
        if len(lines) == 1:  # the leak check sees the running instance: raylet, GCS, actors
            running = _marked_processes(bounded_and_leak_free).values()
            assert any("raylet" in name for name in running) and sum(name == "ray::EpisodeActor" for name in running) >= 1

    executor(specs, source, 2, on_result, env_factory=partial(StepEnv, record=tmp_path, hang_init=1))
    killer.join(timeout=5)
    assert (tmp_path / "hung.pid").exists()
    assert sorted(l["init_state"] for l in lines) == [0, 0, 1, 1, 2, 2]
    assert sorted((l["init_state"], l["setting"]) for l in lines) == sorted((s.init_state, s.setting) for s in specs)
    assert all(l["error"] is None and l["steps"] == 4 for l in lines)
    assert executor.replaced == 1 and "1 replaced" in progress[-1]


def test_faults_retry_deaths_boundedly_and_never_retry_exceptions(source, tmp_path):
    specs = specs_for(inits=(0, 1)) + specs_for(settings=("libero",), inits=(2, 3))
    lines = []
    env = partial(StepEnv, record=tmp_path, raise_init=3, die_init=2, die_times=99)
    RayExecutor(start_timeout_s=START_S, max_attempts=2)(specs, source, 2, lines.append, env_factory=env)
    by_init = {l["init_state"]: l for l in lines}
    assert sorted(l["init_state"] for l in lines) == [0, 0, 1, 1, 2, 3]  # every episode exactly once
    assert by_init[2]["error"].startswith("WorkerDied: the worker process died 2 times while running this episode; last: ")
    assert "ActorDiedError" in by_init[2]["error"]
    assert by_init[3]["error"] == "RuntimeError: simulated physics blow-up" and "Traceback" in by_init[3]["traceback"]
    assert len(list(tmp_path.glob("task0_init3_*.json"))) == 1  # the exception was not retried
    assert len(list(tmp_path.glob("task0_init2_*.json"))) == 2  # the death was, once
    assert all(l["error"] is None for l in lines if l["init_state"] < 2)


def test_a_checkpoint_missing_on_the_workers_fails_before_any_episode(tmp_path):
    lines = []
    missing = ModelSource(str(tmp_path / "not-on-this-node"))
    start = time.monotonic()
    with pytest.raises(RuntimeError, match="checkpoint not readable on Ray node .*not-on-this-node does not exist"):
        RayExecutor(start_timeout_s=START_S)(specs_for(), missing, 2, lines.append, env_factory=partial(StepEnv, record=tmp_path))
    assert lines == [] and time.monotonic() - start < START_S  # refused, not timed out
    with pytest.raises(ValueError, match="--gpus-per-worker"):
        RayExecutor()(specs_for(), ModelSource("x", device="cuda"), 1, lines.append)


def test_without_ray_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    with pytest.raises(RuntimeError, match=r"pip install 'ttf-vla\[ray\]'"):
        RayExecutor()


def test_no_specs_start_nothing(source):
    RayExecutor()([], source, 2, pytest.fail)
    assert not ray.is_initialized()


# --- real LIBERO -----------------------------------------------------------------------------------


@pytest.mark.slow
def test_real_libero_same_lines_and_report_on_both_executors(tiny_checkpoint_dir, tmp_path):
    pytest.importorskip("libero")
    from ttf_vla.evaluation.libero_eval import EvalConfig, evaluate
    from ttf_vla.reporting.report import write_report

    def run(out, workers, executor=None):
        config = EvalConfig(checkpoint=str(tiny_checkpoint_dir), suites=["libero_object"], settings=["off,libero"],
                            out=str(out), trials=1, tasks=[0], max_steps=3, workers=workers)
        return evaluate(config, executor=executor)

    local = run(tmp_path / "local", 1)
    remote = run(tmp_path / "ray", 2, RayExecutor(start_timeout_s=START_S))
    assert comparable(remote.lines) == comparable(local.lines)
    assert all(l["error"] is None and l["steps"] == 3 for l in remote.lines)
    again = run(tmp_path / "ray", 2, RayExecutor(start_timeout_s=START_S))  # resume: nothing left, nothing written twice
    assert len(again.lines) == 2 and len((tmp_path / "ray" / "episodes.jsonl").read_text().splitlines()) == 2
    summaries = []
    for name in ("local", "ray"):
        summary = write_report(tmp_path / name)
        for key in ("paths", "run", "timing"):  # the run's protocol names its --workers; timings differ
            summary.pop(key, None)
        summary["settings"].sort()  # the report orders settings as they first appear in the file
        summaries.append(without_timings(summary))
    assert summaries[0] == summaries[1]


DRIVER = """
import sys
sys.path.insert(0, {tests!r})
from functools import partial
import ray, fake_env, test_ray_executor as t
ray.cloudpickle.register_pickle_by_value(t)
ray.cloudpickle.register_pickle_by_value(fake_env)
from ttf_vla.evaluation.libero_eval import EvalConfig, evaluate
from ttf_vla.evaluation.ray_executor import RayExecutor
config = EvalConfig(checkpoint={checkpoint!r}, suites=["libero_object"], settings=["off,libero"], out={out!r},
                    trials=4, tasks=[0], max_steps=4, workers=2)
evaluate(config, executor=partial(RayExecutor(start_timeout_s={START_S}), env_factory=partial(t.StepEnv, record={record!r})))
"""


@pytest.mark.slow
def test_a_killed_driver_resumes_with_the_same_out(tiny_checkpoint_dir, tmp_path, bounded_and_leak_free):
    pytest.importorskip("libero")
    out, record = tmp_path / "out", tmp_path / "record"
    record.mkdir()
    script = DRIVER.format(tests=str(Path(__file__).parent), checkpoint=str(tiny_checkpoint_dir), out=str(out), record=str(record),
                           START_S=START_S)
    (tmp_path / "driver.py").write_text(script)
    episodes = out / "episodes.jsonl"

    def written() -> int:
        return len(episodes.read_text().splitlines()) if episodes.exists() else 0

    driver = subprocess.Popen([sys.executable, str(tmp_path / "driver.py")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + START_S
        while written() < 2 and driver.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert driver.poll() is None and written() >= 2, "the driver ended or wrote nothing in time"
    finally:
        driver.kill()
        driver.wait(timeout=10)
    assert written() < 8
    # Its Ray instance shares the driver's fate; only Ray's two agents outlive it (a minute or two).
    def ray_core() -> dict:
        return {p: n for p, n in _marked_processes(bounded_and_leak_free).items() if "raylet" in n or "gcs_server" in n}

    deadline = time.monotonic() + 15
    while ray_core() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not ray_core(), "the killed driver's Ray instance is still running"
    _stop(_marked_processes(bounded_and_leak_free))

    driver = subprocess.run([sys.executable, str(tmp_path / "driver.py")], capture_output=True, text=True, timeout=START_S + 60)
    assert driver.returncode == 0, driver.stderr[-3000:]
    lines = [json.loads(l) for l in episodes.read_text().splitlines()]
    keys = [(l["init_state"], l["setting"]) for l in lines]
    assert sorted(keys) == sorted((i, s) for i in range(4) for s in ("off", "libero")) and len(set(keys)) == 8
    assert "resuming:" in (out / "eval.log").read_text()
