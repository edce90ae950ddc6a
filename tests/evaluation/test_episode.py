"""The harness on a scripted stand-in env (fast); the real LIBERO loop is in test_libero_eval.py."""

import json
from dataclasses import replace
from functools import partial

import numpy as np
import pytest

from ttf_vla.evaluation.episode import EpisodeSpec, ModelSource, WorkerContext, run_episode
from ttf_vla.evaluation.local import run_local
from ttf_vla.evaluation.store import ResultsStore
from ttf_vla.runs.jsonl import read_lines

from fake_env import ScriptedEnv, TwoCameraEnv, two_camera_env


def spec(setting="libero", init=0, max_steps=6):
    return EpisodeSpec("libero_object", 0, init, setting, max_steps, "libero_object_no_noops")


@pytest.fixture
def source(tiny_checkpoint_dir):
    return ModelSource(str(tiny_checkpoint_dir))


def test_episode_line_has_every_field(source):
    context = WorkerContext(source, env_factory=partial(ScriptedEnv, succeed_at=4))
    line = run_episode(spec(), context)
    for field in ("suite", "task", "init_state", "setting", "success", "steps", "error", "fusion_rate",
                  "policy_ms", "env_ms", "reused_slots", "total_slots", "instruction", "ttf", "seed", "max_steps"):
        assert field in line
    assert line["success"] and line["steps"] == 4 and line["error"] is None
    assert len(line["policy_step_ms"]) == 4 and sum(line["policy_step_ms"]) == pytest.approx(line["policy_ms"], abs=0.05)
    assert line["total_slots"] == 4 * 512 and 0 < line["fusion_rate"] < 1
    assert line["ttf"]["keyframe"] == 3
    off = run_episode(spec("off"), context)
    assert off["fusion_rate"] == 0.0 and off["total_slots"] == 4 * 512 and off["ttf"] is None


def test_an_exception_is_an_error_not_a_failure(source):
    context = WorkerContext(source, env_factory=partial(ScriptedEnv, fail_at=2))
    line = run_episode(spec(), context)
    assert line["error"] == "RuntimeError: simulated physics blow-up"
    assert "Traceback" in line["traceback"] and not line["success"] and line["steps"] == 1


def test_paired_settings_see_the_same_initial_state(source):
    env = ScriptedEnv("libero_object", 0)
    context = WorkerContext(source, env_factory=lambda *a, **k: env)
    lines = [run_episode(spec(setting, init=init, max_steps=2), context) for init in (3, 5) for setting in ("off", "libero")]
    assert env.inits == [3, 3, 5, 5]
    assert [l["init_state"] for l in lines] == [3, 3, 5, 5]


def test_results_are_written_as_they_end_and_a_restart_skips_them(source, tmp_path):
    store = ResultsStore(tmp_path)
    specs = [spec(s, init=i, max_steps=2) for i in (0, 1) for s in ("off", "libero")]
    seen, started = [], []

    class CountingEnv(ScriptedEnv):
        def reset(self, init_state):
            started.append(init_state)
            return super().reset(init_state)

    def on_result(line):
        store.append(line)
        seen.append((len(read_lines(tmp_path / "episodes.jsonl", repair=False)), len(started)))

    run_local(specs[:3], source, 1, on_result, env_factory=CountingEnv)
    assert seen == [(1, 1), (2, 2), (3, 3)]  # on disk before the next episode starts
    again = ResultsStore(tmp_path)
    pending = [s for s in specs if s.key not in again.done()]
    assert pending == specs[3:]


def test_a_truncated_last_line_is_dropped_and_repaired(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text(json.dumps({"suite": "a", "task": 0, "init_state": 0, "setting": "off"}) + "\n" + '{"suite": "a", "ta')
    store = ResultsStore(tmp_path)
    assert len(store.lines) == 1
    store.append({"suite": "a", "task": 0, "init_state": 1, "setting": "off"})
    assert [l["init_state"] for l in read_lines(path)] == [0, 1]


def test_resuming_with_another_protocol_is_refused(tmp_path):
    store = ResultsStore(tmp_path)
    store.check_protocol({"checkpoint": "/a", "max_steps": 10})
    store.append({"suite": "a", "task": 0, "init_state": 0, "setting": "off"})
    with pytest.raises(ValueError, match="max_steps: 10 -> 20"):
        ResultsStore(tmp_path).check_protocol({"checkpoint": "/a", "max_steps": 20})


def test_resuming_on_other_weights_under_the_same_path_is_refused(tmp_path, tiny_checkpoint_dir):
    from ttf_vla.evaluation.libero_eval import EvalConfig, protocol
    from ttf_vla.models.checkpoints import weights_fingerprint

    run = protocol(EvalConfig(checkpoint=str(tiny_checkpoint_dir), suites=["libero_object"], settings=["off"], out=""))
    assert run["weights"] == weights_fingerprint(tiny_checkpoint_dir)
    store = ResultsStore(tmp_path)
    store.check_protocol(run)
    store.append({"suite": "a", "task": 0, "init_state": 0, "setting": "off"})
    with pytest.raises(ValueError, match="weights: .* the checkpoint's weights changed since"):
        ResultsStore(tmp_path).check_protocol({**run, "weights": "0123456789abcdef"})
    moved = ResultsStore(tmp_path)  # the same weights elsewhere (a run directory committed, resumed in a clone)
    moved.check_protocol({**run, "checkpoint": "/elsewhere/libero-object-small"})
    assert json.loads((tmp_path / "run.json").read_text())["checkpoint"] == "/elsewhere/libero-object-small"
    with pytest.raises(ValueError, match="checkpoint: .* weights: "):  # moved and changed
        ResultsStore(tmp_path).check_protocol({**run, "weights": "0123456789abcdef"})
    before = ResultsStore(tmp_path / "before")  # a folder from before the fingerprint resumes
    before.check_protocol({k: v for k, v in run.items() if k != "weights"})
    before.append({"suite": "a", "task": 0, "init_state": 0, "setting": "off"})
    ResultsStore(tmp_path / "before").check_protocol(run)


# Recorded with the code before perturbations existed (3f3e3bc): tiny checkpoint seed 0, ScriptedEnv, init 2, 6 steps.
UNPERTURBED_DIGESTS = {"off": "94066a41235d10b0", "libero": "94066a41235d10b0"}


def record_policy_inputs(monkeypatch):
    """Every image a policy receives, keyed by the policy's setting label, in order."""
    from ttf_vla.policies import OpenVLAPolicy

    seen = {}
    act = OpenVLAPolicy.act

    def recording(self, image, *args, **kwargs):
        seen.setdefault(self.setting.label, []).append(np.array(image))
        return act(self, image, *args, **kwargs)

    monkeypatch.setattr(OpenVLAPolicy, "act", recording)
    return seen


def perturbed(setting, perturb, max_steps=4):
    return EpisodeSpec("libero_object", 0, 2, setting, max_steps, "libero_object_no_noops", perturb=perturb)


@pytest.mark.parametrize("perturb", ["noise:std=0.05", "occlude:size=0.3,p=0.5,frames=2", "stall:p=0.5", "jitter:px=6", "jpeg:q=5", "flicker:amp=0.2"])
def test_a_perturbed_arm_changes_what_the_policy_sees_and_its_pair_sees_the_same(source, monkeypatch, perturb):
    context = WorkerContext(source, env_factory=ScriptedEnv)  # its frames follow the step, not the actions
    seen = record_policy_inputs(monkeypatch)
    clean = run_episode(perturbed("off", ""), context)
    seen_clean = seen.pop("off")
    lines = [run_episode(perturbed(setting, perturb), context) for setting in ("off", "libero")]
    assert "perturb" not in clean and all(line["perturb"] == perturb and line["error"] is None for line in lines)
    off, libero = seen["off"], seen[next(label for label in seen if label != "off")]
    assert len(off) == len(libero) == 4
    assert all(np.array_equal(a, b) for a, b in zip(off, libero))  # the same perturbed frames for the pair
    assert any(not np.array_equal(a, b) for a, b in zip(off, seen_clean))  # and not the clean ones


def test_an_unperturbed_episode_is_what_it_was_before_perturbations_existed(source):
    """Action digests recorded on the tree before `--perturb` existed (3f3e3bc), same tiny model and env."""
    context = WorkerContext(source, env_factory=ScriptedEnv)
    digests = {setting: run_episode(perturbed(setting, "", max_steps=6), context)["actions"] for setting in ("off", "libero")}
    assert digests == UNPERTURBED_DIGESTS


def test_a_scene_perturbation_reaches_the_env_reset_and_frames_stay_untouched(source):
    class SceneEnv(ScriptedEnv):
        scenes = []

        def reset(self, init_state, scene=None, scene_seed=()):
            self.scenes.append(None if scene is None else scene.label)
            assert (scene is None) == (scene_seed == ())  # a scene gets the episode's seed
            return super().reset(init_state)

    context = WorkerContext(source, env_factory=SceneEnv)
    light = run_episode(perturbed("off", "light:scale=0.5", max_steps=2), context)
    clean = run_episode(perturbed("off", "", max_steps=2), context)
    assert SceneEnv.scenes == ["light:scale=0.5", None]
    assert light["actions"] == clean["actions"]  # the stand-in env ignores the scene: the frames were not touched


# --------------------------------------------------------------------------- OpenVLA-OFT


@pytest.fixture(scope="module")
def oft_source(tmp_path_factory):
    from ttf_vla.models.oft import make_oft_checkpoint

    return ModelSource(str(make_oft_checkpoint(tmp_path_factory.mktemp("oft") / "tiny")))


def test_an_oft_episode_queries_once_per_chunk_and_executes_it_open_loop(oft_source):
    from ttf_vla.envs.preprocess import postprocess_action, preprocess_libero_frame
    from ttf_vla.policies import OFTPolicy

    built = []

    def factory(suite, task, resolution, wrist=False):
        built.append(TwoCameraEnv(suite, task, resolution, wrist=wrist))
        return built[-1]

    context = WorkerContext(oft_source, env_factory=factory)
    line = run_episode(spec("off", init=1, max_steps=19), context)
    (env,) = built
    assert env.wrist is True  # the harness asks for the wrist camera
    assert line["error"] is None and line["steps"] == 19 and line["queries"] == 3  # 8 + 8 + 3 of the third chunk
    assert len(line["policy_step_ms"]) == 3 and line["total_slots"] == 3 * 2 * 512 and line["ttf"] is None

    policy = OFTPolicy(context.checkpoint)  # the first two chunks, from the frames of steps 0 and 8
    for query, step in enumerate((0, 8)):
        obs = {"t": step, "init": 1}
        chunk = policy.act_chunk(preprocess_libero_frame(env.frame(obs), center_crop=True),
                                 preprocess_libero_frame(env.wrist_frame(obs), center_crop=True),
                                 env.proprio(obs), env.instruction, "libero_object_no_noops")
        np.testing.assert_array_equal(np.stack(env.executed[8 * query : 8 * query + 8]), postprocess_action(chunk))


def test_ttf_on_an_oft_episode_fuses_per_camera_and_draws_both(oft_source, tmp_path):
    from PIL import Image

    def factory(suite, task, resolution, wrist=False):
        return TwoCameraEnv(suite, task, resolution, wrist=wrist)

    context = WorkerContext(oft_source, env_factory=factory, video_dir=str(tmp_path))
    off = run_episode(spec("off", max_steps=24), context)
    line = run_episode(spec("libero", max_steps=24), context)
    assert line["queries"] == 3 and line["ttf"]["topk"] == 70 and line["total_slots"] == 3 * 4 * 256
    assert 0 < line["fusion_rate"] < 1 and line["total_slots_per_camera"] == {"primary": 3 * 2 * 256, "wrist": 3 * 2 * 256}
    assert sum(line["reused_slots_per_camera"].values()) == line["reused_slots"]
    assert line["actions"] != off["actions"]  # the block moves: reused tokens are stale, so the chunks move
    with Image.open(line["video"]) as gif:
        assert gif.n_frames == 3 and gif.size == (2 * 224, 224)  # one frame per query, both cameras


def test_an_oft_run_refuses_kv_reuse_settings_before_any_episode(oft_source, tmp_path):
    from ttf_vla.evaluation.libero_eval import EvalConfig, plan

    pytest.importorskip("libero")
    config = EvalConfig(checkpoint=oft_source.checkpoint, suites=["libero_object"], settings=["off", "ttf-kqv"], out=str(tmp_path))
    with pytest.raises(ValueError, match="--ttf ttf-kqv: setting 'ttf-kqv' does not run on OpenVLA-OFT"):
        plan(config)
    assert len(plan(config.__class__(**{**config.__dict__, "settings": ["off", "libero"], "trials": 1, "tasks": [0]}))) == 2


def test_envs_give_an_oft_run_the_local_executors_lines(oft_source):
    from ttf_vla.evaluation.vector import VectorExecutor

    # Perturbed too: each camera's perturbation sees every step's frame in both executors.
    specs = [replace(spec(s, init=i, max_steps=19), perturb=p) for i in (0, 1) for s in ("off", "libero")
             for p in ("", "stall:p=0.5")]
    local = []
    run_local(specs, oft_source, 1, local.append, env_factory=two_camera_env)
    assert all(line["error"] is None and line["steps"] == 19 and line["queries"] == 3 for line in local)

    def comparable(lines, drop=()):
        drop = ("worker", "policy_ms", "policy_step_ms", "env_ms", "episode_s", "reset_ms", "env_build_ms", *drop)
        return sorted((json.dumps({k: v for k, v in line.items() if k not in drop}, sort_keys=True) for line in lines))

    one = []  # one simulator: every query alone, so the chunks are bit for bit the local ones
    VectorExecutor(1)(specs, oft_source, 1, one.append, env_factory=two_camera_env)
    assert comparable(one) == comparable(local)  # the action digests included
    shared, executor = [], VectorExecutor(3)
    executor(specs, oft_source, 1, shared.append, env_factory=two_camera_env)
    assert max(executor.batches) > 1  # OFT episodes shared forwards
    # A batched chunk equals its query alone within float tolerance (test_oft_policy), not bit for bit: its
    # continuous actions then digest differently; everything else is the local line.
    assert comparable(shared, drop=("actions",)) == comparable(local, drop=("actions",))
