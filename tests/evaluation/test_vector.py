"""`eval libero --envs N`: simulator processes feeding one batched policy give the local executor's lines."""

from functools import partial

import pytest

from fake_env import StepEnv, comparable, recorded_actions, specs_for
from ttf_vla.evaluation.episode import EpisodeSpec, ModelSource
from ttf_vla.evaluation.local import run_local
from ttf_vla.evaluation.vector import VectorExecutor


@pytest.fixture
def source(tiny_checkpoint_dir):
    return ModelSource(str(tiny_checkpoint_dir))


def test_envs_and_local_give_the_same_lines(source, tmp_path):
    keys = ("libero_object_no_noops", "libero_spatial_no_noops")  # the two inits' actions differ: a mix-up shows
    specs = [EpisodeSpec("libero_object", 0, i, s, 4, key) for i, key in enumerate(keys) for s in ("off", "libero", "libero:K=2")]
    for name in ("local", "envs"):
        (tmp_path / name).mkdir()
    local, vector = [], []
    run_local(specs, source, 1, local.append, env_factory=partial(StepEnv, record=tmp_path / "local"))
    executor = VectorExecutor(3)
    executor(specs, source, 1, vector.append, env_factory=partial(StepEnv, record=tmp_path / "envs"))
    assert comparable(vector) == comparable(local)  # the action digests included
    assert all(line["error"] is None and line["steps"] == 4 and len(line["policy_step_ms"]) == 4 for line in vector)
    assert recorded_actions(tmp_path / "envs") == recorded_actions(tmp_path / "local")
    assert max(executor.batches) > 1 and "3 envs" in executor.describe()  # episodes really shared forwards
    assert len({line["worker"] for line in vector}) == 3


def test_a_dying_simulator_costs_no_episode_and_errors_are_not_retried(source, tmp_path):
    specs = specs_for(inits=(0, 1)) + specs_for(settings=("libero",), inits=(2, 3, 4))
    lines = []
    env = partial(StepEnv, record=tmp_path, raise_init=3, die_init=2, die_times=1)
    VectorExecutor(2)(specs, source, 1, lines.append, env_factory=env)
    by_init = {(l["init_state"], l["setting"]): l for l in lines}
    assert sorted(by_init) == sorted((s.init_state, s.setting) for s in specs) and len(lines) == len(specs)
    assert by_init[(2, "libero")]["error"] is None and by_init[(2, "libero")]["steps"] == 4  # rerun after the death
    assert by_init[(3, "libero")]["error"] == "RuntimeError: simulated physics blow-up"
    assert len(list(tmp_path.glob("task0_init3_*.json"))) == 1  # the exception was not retried
    assert len(list(tmp_path.glob("task0_init2_*.json"))) == 2  # the death was, once
    always = []
    VectorExecutor(2)(specs_for(settings=("off",), inits=(5,)), source, 1, always.append,
                      env_factory=partial(StepEnv, record=tmp_path, die_init=5, die_times=99))
    assert always[0]["error"].startswith("WorkerDied: the worker process died 2 times")


def test_a_query_that_fails_in_a_batch_fails_its_episode_alone(source, tmp_path):
    specs = [EpisodeSpec("libero_object", 0, i, "libero", 4, key) for i, key in enumerate(["libero_object_no_noops", "no-such-key"])]
    lines = []
    VectorExecutor(2)(specs, source, 1, lines.append, env_factory=partial(StepEnv, record=tmp_path))
    by_init = {l["init_state"]: l for l in lines}
    assert by_init[0]["error"] is None and by_init[0]["steps"] == 4
    assert "no-such-key" in by_init[1]["error"] and by_init[1]["steps"] == 0


def test_envs_needs_one_model_process(source):
    with pytest.raises(ValueError, match="leave --workers at 1"):
        VectorExecutor(2)(specs_for(), source, 2, print)
    with pytest.raises(ValueError, match="--envs must be an int >= 1"):
        VectorExecutor(0)


def test_the_command_refuses_envs_beside_workers_or_ray(tiny_checkpoint_dir, tmp_path, capsys):
    from ttf_vla.cli import main

    for extra in (["--workers", "2"], ["--executor", "ray"]):
        assert main(["eval", "libero", "--checkpoint", str(tiny_checkpoint_dir), "--envs", "2", "--out", str(tmp_path), *extra]) == 2
        assert "--envs runs its simulators beside one model" in capsys.readouterr().err
    assert not (tmp_path / "episodes.jsonl").exists()
