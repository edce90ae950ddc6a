"""pi0 through `eval libero`'s episode code on a stand-in env: openpi's LIBERO protocol, as its family declares it."""

import json
from dataclasses import asdict, replace

import numpy as np
import pytest

from ttf_vla.envs.protocols import OPENPI, resize_with_pad
from ttf_vla.evaluation.episode import EpisodeSpec, ModelSource, WorkerContext, run_episode
from ttf_vla.evaluation.local import run_local
from ttf_vla.evaluation.vector import VectorExecutor

from fake_env import OpenpiEnv, openpi_env


@pytest.fixture(scope="module")
def pi0_source(tmp_path_factory):
    from ttf_vla.models.pi0 import make_pi0_checkpoint

    return ModelSource(str(make_pi0_checkpoint(tmp_path_factory.mktemp("pi0") / "tiny")))


def pi0_spec(setting="off", init=1, max_steps=12, seed=7):
    return EpisodeSpec("libero_object", 0, init, setting, max_steps, None, center_crop=False, seed=seed, protocol="openpi")


def openpi_images(env, obs) -> dict:
    """openpi's main.py: each render rotated 180 degrees, then resize_with_pad to 224."""
    return {"primary": resize_with_pad(np.ascontiguousarray(env.frame(obs)[::-1, ::-1]), 224, 224),
            "wrist": resize_with_pad(np.ascontiguousarray(env.wrist_frame(obs)[::-1, ::-1]), 224, 224)}


def test_a_pi0_episode_runs_openpis_protocol(pi0_source, monkeypatch):
    from ttf_vla.policies import Observation, Pi0Policy

    built, seen = [], []

    def factory(suite, task, resolution, **options):
        built.append(OpenpiEnv(suite, task, resolution, **options))
        return built[-1]

    infer = Pi0Policy.infer

    def recording(self, observation):
        seen.append(observation)
        return infer(self, observation)

    monkeypatch.setattr(Pi0Policy, "infer", recording)
    context = WorkerContext(pi0_source, env_factory=factory)
    line = run_episode(pi0_spec(), context)
    (env,) = built
    assert env.wrist is True and env.seed == 7  # both cameras, and the run's seed reaches env.seed
    assert line["error"] is None and line["steps"] == 12 and line["queries"] == 3  # 5 + 5 + 2 of the third chunk
    assert line["protocol"] == "openpi" and line["unnorm_key"] is None and line["center_crop"] is False
    assert line["total_slots"] == 3 * 2 * 256 and len(line["policy_step_ms"]) == 3

    seen = seen[1:]  # the first was the context's warm-up
    assert len(seen) == 3
    reference = Pi0Policy(context.checkpoint)  # a fresh policy: the same noise from its own generator
    for query, step in enumerate((0, 5, 10)):
        obs = {"t": step, "init": 1}
        expected = openpi_images(env, obs)
        for camera in ("primary", "wrist"):
            np.testing.assert_array_equal(seen[query].images[camera], expected[camera])
        # The float64 state, as openpi's client sends it (the float32 OFT reads would lose the 1e-9).
        assert seen[query].proprio.dtype == np.float64 and seen[query].proprio[0] == 0.01 * step + 1e-9
        assert seen[query].instruction == env.instruction and seen[query].unnorm_key is None
        chunk = reference.infer(Observation(expected, env.instruction, env.proprio(obs, np.float64)))
        executed = np.stack(env.executed[5 * query : 5 * query + 5])
        np.testing.assert_array_equal(executed, chunk[: len(executed)])  # stepped raw: no gripper binarising
    assert not np.isin(np.stack(env.executed)[:, -1], (-1.0, 0.0, 1.0)).all()


def test_openpis_env_seed_follows_the_runs_seed_and_openvlas_stays_0(pi0_source, tiny_checkpoint_dir):
    from ttf_vla.evaluation.simulators import env_options

    assert env_options(asdict(pi0_spec(seed=3)), ("primary", "wrist")) == {"wrist": True, "seed": 3}
    openvla = EpisodeSpec("libero_object", 0, 1, "off", 4, "libero_object_no_noops", seed=3)
    assert env_options(asdict(openvla), ("primary",)) == {}  # env.seed(0): LiberoEnv's default, passed as before
    assert "protocol" not in openvla.to_dict()  # its lines stay as they were before protocols were declared


def test_envs_give_a_pi0_run_the_local_executors_lines(pi0_source):
    specs = [pi0_spec("off", max_steps=7), pi0_spec("libero", max_steps=7)]
    local, vector = [], []
    run_local(specs, pi0_source, 1, local.append, env_factory=openpi_env)
    VectorExecutor(1)(specs, pi0_source, 1, vector.append, env_factory=openpi_env)

    def comparable(lines):
        drop = ("worker", "policy_ms", "policy_step_ms", "env_ms", "episode_s", "reset_ms", "env_build_ms")
        return sorted(json.dumps({k: v for k, v in line.items() if k not in drop}, sort_keys=True) for line in lines)

    assert all(line["error"] is None and line["queries"] == 2 for line in local)
    assert comparable(vector) == comparable(local)  # the action digests included: the simulator process runs openpi's too


def test_the_protocol_refuses_a_centre_crop_and_names_its_steps():
    assert OPENPI.check_center_crop(None) is False and OPENPI.check_center_crop(False) is False
    with pytest.raises(ValueError, match="the openpi LIBERO protocol has no centre crop"):
        OPENPI.check_center_crop(True)
    with pytest.raises(ValueError, match="LIBERO renders the cameras primary, wrist; the policy reads left"):
        OPENPI.frame_method("left")
    with pytest.raises(ValueError, match="a LIBERO action has 7 values, got shape \\(6,\\)"):
        OPENPI.env_action(np.zeros(6))
    assert OPENPI.describe(7, False) == ("LIBERO protocol openpi: env.seed(7), images rotate 180, resize_with_pad to 224 "
                                         "(PIL bilinear, black bars), proprio float64, actions stepped as answered")


def test_a_pi0_plan_takes_its_protocol_and_its_one_set_of_statistics_from_the_registry(pi0_source, tmp_path):
    from ttf_vla.evaluation.libero_eval import EvalConfig, plan, protocol

    pytest.importorskip("libero")
    config = EvalConfig(checkpoint=pi0_source.checkpoint, suites=["libero_object"], settings=["off,libero"],
                        out=str(tmp_path), trials=1, tasks=[0])
    specs = plan(config)
    assert [(s.setting, s.protocol, s.unnorm_key, s.center_crop, s.max_steps) for s in specs] == [
        ("off", "openpi", None, False, 280), ("libero", "openpi", None, False, 280)]  # no "no action statistics" stop
    run = protocol(config)
    assert run["protocol"] == {"name": "openpi", "env_seed": 7, "image": "openpi", "proprio": "float64", "action": "raw"}
    assert run["center_crop"] is False and protocol(replace(config, seed=3))["protocol"]["env_seed"] == 3
    with pytest.raises(ValueError, match="the openpi LIBERO protocol has no centre crop"):
        plan(replace(config, center_crop=True))


def test_a_resumed_run_refuses_a_protocol_change(pi0_source, tiny_checkpoint_dir, tmp_path):
    from ttf_vla.evaluation.libero_eval import EvalConfig, protocol
    from ttf_vla.evaluation.store import ResultsStore

    openvla = protocol(EvalConfig(checkpoint=str(tiny_checkpoint_dir), suites=["libero_object"], settings=["off"], out=""))
    assert openvla["protocol"]["name"] == "openvla" and openvla["protocol"]["env_seed"] == 0 and openvla["center_crop"] is True
    store = ResultsStore(tmp_path)
    store.check_protocol(openvla)
    store.append({"suite": "libero_object", "task": 0, "init_state": 0, "setting": "off"})
    changed = {**openvla, "protocol": {**openvla["protocol"], "image": "openpi"}}
    with pytest.raises(ValueError, match="different protocol \\(protocol: .*'image': 'openvla'.* -> .*'image': 'openpi'"):
        ResultsStore(tmp_path).check_protocol(changed)
    before = ResultsStore(tmp_path / "before")  # a folder from before protocols were recorded resumes as before
    before.check_protocol({k: v for k, v in openvla.items() if k != "protocol"})
    before.append({"suite": "libero_object", "task": 0, "init_state": 0, "setting": "off"})
    ResultsStore(tmp_path / "before").check_protocol(openvla)
