"""The simulator stack: recorded, checked against the benchmark's, and refused when it drifts (a faked version)."""

import json

import pytest

from ttf_vla.cli import main
from ttf_vla.envs import simulator
from ttf_vla.envs.simulator import BENCHMARK_STACK, SimulatorDrift, check_simulator, simulator_stack, stack_drift
from ttf_vla.evaluation.store import ResultsStore


def test_the_installed_stack_is_the_benchmarks():
    # The project's own install (both README commands) pins it; this fails on an unpinned one.
    stack = simulator_stack()
    assert {k: stack[k] for k in BENCHMARK_STACK} == BENCHMARK_STACK
    assert stack["MUJOCO_GL"] == "egl"  # set by ttf_vla.envs.libero on import unless the user chose
    assert stack_drift(stack) == [] and check_simulator() == stack


def test_another_mujoco_is_refused_with_what_is_installed_expected_and_why(mujoco_317):
    with pytest.raises(SimulatorDrift) as caught:
        check_simulator()
    message = str(caught.value)
    assert "mujoco 3.17.0 (benchmark: 3.3.2)" in message
    assert "darker" in message and "bowl" in message  # why it matters
    assert "mujoco==3.3.2" in message and "--allow-sim-drift" in message  # what to do
    assert check_simulator(allow_drift=True)["mujoco"] == "3.17.0"


def test_drift_phrases():
    assert stack_drift(None) == ["simulator stack not recorded"]
    assert stack_drift({**BENCHMARK_STACK, "robosuite": None}) == ["robosuite not installed (benchmark: 1.4.0)"]


def test_eval_refuses_to_start_before_writing_anything(mujoco_317, tiny_checkpoint_dir, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["eval", "libero", "--checkpoint", str(tiny_checkpoint_dir), "--tasks", "0", "--trials", "1", "--out", str(out)])
    assert code == 2 and not out.exists()
    assert "mujoco 3.17.0 (benchmark: 3.3.2)" in capsys.readouterr().err


def test_doctor_says_whether_the_stack_is_the_benchmarks(capsys, monkeypatch):
    assert main(["doctor"]) == 0
    assert "This is the LIBERO benchmark's simulator stack." in capsys.readouterr().out
    real = simulator._version
    monkeypatch.setattr(simulator, "_version", lambda name: "3.17.0" if name == "mujoco" else real(name))
    assert main(["doctor"]) == 1
    out = capsys.readouterr().out
    assert "3.17.0         3.3.2          DIFFERS" in out and "not the LIBERO benchmark's" in out


def test_a_resume_refuses_to_mix_two_stacks(tmp_path):
    pinned = {**BENCHMARK_STACK, "MUJOCO_GL": "egl"}
    other = {**pinned, "mujoco": "3.17.0"}
    store = ResultsStore(tmp_path)
    store.check_protocol({"checkpoint": "c", "simulator": pinned})
    store.append({"suite": "libero_object", "task": 0, "init_state": 0, "setting": "off", "success": True, "simulator": pinned})
    ResultsStore(tmp_path).check_protocol({"checkpoint": "c", "simulator": pinned})  # the same stack resumes
    with pytest.raises(ValueError, match="another stack .*mujoco 3.3.2.*this run is on mujoco 3.17.0"):
        ResultsStore(tmp_path).check_protocol({"checkpoint": "c", "simulator": other})
    # Episodes from before stacks were recorded cannot be vouched for either.
    legacy = tmp_path / "legacy"
    (legacy / "episodes.jsonl").parent.mkdir()
    (legacy / "episodes.jsonl").write_text(json.dumps({"suite": "libero_object", "task": 0, "init_state": 0, "setting": "off",
                                                       "success": True}) + "\n")
    with pytest.raises(ValueError, match="not recorded"):
        ResultsStore(legacy).check_protocol({"checkpoint": "c", "simulator": pinned})
