"""Collection on the real LIBERO env (slow: builds an env and runs one expert episode)."""

import json

import numpy as np
import pytest

from ttf_vla.demos import collect as C
from ttf_vla.demos.store import Episode, append_attempt, kept_episodes, read_attempts, read_episode, write_episode
from ttf_vla.envs.simulator import SimulatorDrift, simulator_stack
from ttf_vla.models.openvla.checkpoint import CheckpointError


def test_config_is_checked():
    with pytest.raises(ValueError, match="episodes"):
        C.CollectConfig(episodes=0)
    with pytest.raises(ValueError, match="noise"):
        C.CollectConfig(noise=-1)
    with pytest.raises(ValueError, match="side_approach"):
        C.CollectConfig(side_approach=0.2)
    with pytest.raises(ValueError, match=r"grip_below_top is in metres, within \[0.005, 0.03\]"):
        C.CollectConfig(grip_below_top=0.05)
    assert C.CollectConfig(episodes=7).attempt_cap == 14
    with pytest.raises(ValueError, match="perturbs frames; demonstrations take a scene perturbation"):
        C.CollectConfig(scene="noise:std=0.1")
    assert C.CollectConfig(scene="texture:srgb=0.5").scene == "texture:srgb=0.5,gain=0,marked=0"
    assert C.CollectConfig(twin_look="texture:marked=1").twin_look == "texture:srgb=0,gain=0,marked=1"
    with pytest.raises(ValueError, match="a twin look changes textures only"):
        C.CollectConfig(twin_look="light:scale=0.5")
    with pytest.raises(ValueError, match="twin_drives is a share"):
        C.CollectConfig(twin_drives=1.5)
    with pytest.raises(ValueError, match="needs a policy and a twin_look"):
        C.CollectConfig(twin_look="texture:marked=1", twin_drives=0.5)


@pytest.mark.slow
def test_expert_episode_is_kept_and_a_rerun_adds_nothing(tmp_path):
    config = C.CollectConfig(tasks=(0,), episodes=1, noise=0.1)
    summary = C.collect(config, tmp_path)
    assert summary[0]["kept"] == 1 and summary[0]["success_rate"] == 1.0
    (path,) = kept_episodes(tmp_path)
    episode = read_episode(path)
    assert episode.frames.shape[1:] == (224, 224, 3) and episode.frames.std() > 5
    assert 50 < len(episode.actions) < 280
    assert np.all(np.abs(episode.actions) <= 1) and np.all(episode.actions[:, 3:6] == 0)
    assert set(np.unique(episode.actions[:, 6])) == {-1.0, 1.0} and episode.actions[0, 6] == -1.0  # open, then grasp
    # The wrist view and the proprio of every frame (OpenVLA-OFT's inputs): the hand moves, the fingers close.
    assert episode.wrist_frames.shape == episode.frames.shape and episode.wrist_frames.std() > 5
    assert not np.array_equal(episode.wrist_frames[0], episode.frames[0])
    assert episode.proprio.shape == (len(episode.actions), 8) and episode.proprio.dtype == np.float32
    travel = np.linalg.norm(episode.proprio[-1, :3] - episode.proprio[0, :3])
    assert travel > 0.1 and episode.proprio[0, 6] - episode.proprio[0, 7] > 0.07  # moved 10+ cm; fingers open at first
    assert np.allclose(np.linalg.norm(episode.proprio[:, 3:6], axis=1), np.pi, atol=0.2)  # pointing down: ~180 degrees
    C.collect(config, tmp_path)  # resumed: the task already has its episode
    assert len(read_attempts(tmp_path)) == 1
    with pytest.raises(ValueError, match="noise"):
        C.collect(C.CollectConfig(tasks=(0,), episodes=1, noise=0.3), tmp_path)
    with pytest.raises(ValueError, match="side_approach"):
        C.collect(C.CollectConfig(tasks=(0,), episodes=1, noise=0.1, side_approach=0.06), tmp_path)

    env = C._env_cache[("libero_object", 0)]

    def layout(obs):  # every object's position (some objects barely move between placements)
        return np.concatenate([v for k, v in sorted(obs.items()) if k.endswith("_pos") and not k.startswith("robot")])

    first, again, other = (layout(env.reset_random(s)) for s in (11, 11, 12))
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)


@pytest.mark.slow
def test_side_approach_keeps_the_hand_off_the_top_of_the_object_until_it_closes():
    from ttf_vla.demos.expert import ScriptedExpert
    from ttf_vla.envs.libero import LiberoEnv

    env = LiberoEnv("libero_object", 3)  # bbq sauce: the grip point is below the cap
    try:
        obs = env.reset_random(80001)
        expert = ScriptedExpert(env, side_approach=0.06)
        expert.reset(obs)
        closed_at, success = None, False
        for step in range(200):
            action = expert.act(obs)
            if closed_at is None:
                if action[6] > 0:
                    closed_at = step
                else:  # open hand over the object: only at the grip height, never higher
                    eef, obj = obs["robot0_eef_pos"], obs[expert.target_key]
                    if np.linalg.norm(eef[:2] - obj[:2]) < 0.02:
                        assert eef[2] < obj[2] + expert._grasp_rel + 0.015, step
            obs, success = env.step(action)
            if success:
                break
    finally:
        env.close()
    assert closed_at is not None and success


def test_a_deeper_side_grip_lowers_the_grip_on_a_short_bottle():
    from ttf_vla.demos.expert import ScriptedExpert
    from ttf_vla.envs.libero import LiberoEnv

    env = LiberoEnv("libero_object", 3)  # bbq sauce: the side approach's palm clearance sets its grip height
    try:
        obs = env.reset_random(80001)
        usual, deeper = ScriptedExpert(env, side_approach=0.06), ScriptedExpert(env, side_approach=0.06, grip_below_top=0.025)
        usual.reset(obs)
        deeper.reset(obs)
    finally:
        env.close()
    assert usual._grasp_rel == pytest.approx(usual._top - 0.02) and deeper._grasp_rel == pytest.approx(usual._grasp_rel - 0.005)


@pytest.mark.slow
def test_policy_driven_rollouts_are_kept_with_expert_labels(tmp_path, tiny_checkpoint_dir):
    config = C.CollectConfig(tasks=(0,), episodes=1, noise=0.0, max_steps=6, policy=str(tiny_checkpoint_dir))
    summary = C.collect(config, tmp_path / "dagger")
    assert summary[0]["kept"] == 1 and summary[0]["success_rate"] == 0.0  # six random-policy steps: kept all the same
    episode = read_episode(kept_episodes(tmp_path / "dagger")[0])
    assert episode.frames.shape == (6, 224, 224, 3)
    assert np.all(episode.actions[:, 6] == -1.0) and np.all(np.abs(episode.actions[:, :3]) <= 1)  # the expert's: open, approach
    # An OpenVLA-OFT checkpoint drives too (its chunks open loop: Driver's own test), in the same env.
    from ttf_vla.models.oft import make_oft_checkpoint

    oft = make_oft_checkpoint(tmp_path / "oft")
    summary = C.collect(C.CollectConfig(tasks=(0,), episodes=1, noise=0.0, max_steps=10, policy=str(oft)), tmp_path / "oft-dagger")
    assert summary[0]["kept"] == 1 and read_episode(kept_episodes(tmp_path / "oft-dagger")[0]).frames.shape[0] == 10
    with pytest.raises(ValueError, match="policy"):
        C.collect(C.CollectConfig(tasks=(0,), episodes=1, noise=0.0, max_steps=6), tmp_path / "dagger")
    with pytest.raises(CheckpointError, match="checkpoint"):
        C.collect(C.CollectConfig(tasks=(0,), policy=str(tmp_path / "nowhere")), tmp_path / "other")


def test_gripper_noise_is_a_probability():
    with pytest.raises(ValueError, match="gripper_noise"):
        C.CollectConfig(gripper_noise=1.5)


def test_expert_progress_reports_success_over_all_attempts(tmp_path):
    import io

    from ttf_vla.runs.progress import Progress

    stream = io.StringIO()
    progress = Progress(4, stream=stream, show_success=False)
    done = {}
    for seed, success in enumerate([True, False, True]):
        line = {"task": 0, "seed": seed, "success": success, "steps": 99 if success else 280, "kept": success}
        C._record(tmp_path, done, line, progress)
    last = stream.getvalue().splitlines()[-1]
    assert last.startswith("[2/4] |") and "expert success 2/3 attempts (67%)" in last  # not the kept-only 100%
    assert "expert failed in 280 steps" in stream.getvalue()


def test_an_oft_driver_runs_each_chunk_open_loop_and_an_openvla_one_acts_every_step(tiny_checkpoint):
    import torch

    from ttf_vla.envs.preprocess import postprocess_action, preprocess_libero_frame
    from ttf_vla.models.oft import random_oft_checkpoint
    from ttf_vla.policies import OFTPolicy
    from ttf_vla.policies import OpenVLAPolicy

    torch.set_num_threads(1)
    key = "libero_object_no_noops"
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (10, 2, 256, 256, 3), dtype=np.uint8)  # raw renders: third-person, wrist
    states = rng.uniform(-0.5, 0.5, (10, 8))

    def crop(frame):
        return preprocess_libero_frame(frame, center_crop=True)

    oft = random_oft_checkpoint("tiny", seed=0)
    driver = C.Driver(oft, key)
    driven = [driver.act(*frames[t], states[t], "pick up the milk") for t in range(10)]
    reference = OFTPolicy(oft)
    expected = [*reference.act_chunk(crop(frames[0, 0]), crop(frames[0, 1]), states[0], "pick up the milk", key),
                *reference.act_chunk(crop(frames[8, 0]), crop(frames[8, 1]), states[8], "pick up the milk", key)[:2]]
    assert driver.policy.step == 2  # queries at steps 0 and 8 only
    np.testing.assert_array_equal(np.stack(driven), postprocess_action(np.stack(expected)))
    driver.reset()
    assert driver.policy.step == 0 and not driver.queue

    driver = C.Driver(tiny_checkpoint, key)
    single = OpenVLAPolicy(tiny_checkpoint, setting="off")
    for t in range(3):
        np.testing.assert_array_equal(driver.act(*frames[t], states[t], "pick up the milk"),
                                      postprocess_action(single.act(crop(frames[t, 0]), "pick up the milk", key)))


@pytest.mark.slow
def test_a_scene_randomised_collection_changes_each_attempts_scene_and_keeps_its_label(tmp_path, tiny_checkpoint_dir):
    def first_frame(out, scene):
        config = C.CollectConfig(tasks=(0,), episodes=1, noise=0.0, max_steps=2, policy=str(tiny_checkpoint_dir), scene=scene)
        C.collect(config, out)
        return read_episode(kept_episodes(out)[0]).frames[0].astype(float)

    plain = first_frame(tmp_path / "plain", "")
    textured = first_frame(tmp_path / "textured", "texture:srgb=0.5,gain=0.2")
    again = first_frame(tmp_path / "again", "texture:srgb=0.5,gain=0.2")
    assert abs(textured - plain).mean() > 5 and abs(textured - again).max() == 0  # drawn from the attempt's seed
    assert json.loads((tmp_path / "textured" / "demos.json").read_text())["scene"] == "texture:srgb=0.5,gain=0.2,marked=0"
    with pytest.raises(ValueError, match="scene="):
        C.collect(C.CollectConfig(tasks=(0,), episodes=1, noise=0.0, max_steps=2, policy=str(tiny_checkpoint_dir)), tmp_path / "textured")


@pytest.mark.slow
def test_twin_frames_are_the_same_states_in_the_twin_look_and_a_twin_driven_rollout_sees_them(tmp_path, tiny_checkpoint_dir,
                                                                                               monkeypatch):
    from ttf_vla.envs.preprocess import preprocess_libero_frame

    seen = []  # what the driving policy was shown, as stored
    act = C.Driver.act
    monkeypatch.setattr(C.Driver, "act", lambda self, frame, *rest: seen.append(preprocess_libero_frame(frame, center_crop=False))
                        or act(self, frame, *rest))

    def episode(out, **options):
        seen.clear()
        config = C.CollectConfig(tasks=(2,), episodes=1, noise=0.0, max_steps=3, policy=str(tiny_checkpoint_dir), **options)
        C.collect(config, out)
        return read_episode(kept_episodes(out)[0]), read_attempts(out)[0]

    # The salad dressing shows both of the marked textures; a random tiny policy drives, so its view steers.
    own, own_line = episode(tmp_path / "own", twin_look="texture:marked=1")
    np.testing.assert_array_equal(np.stack(seen), own.frames)  # not driven by the twin: its own view
    plain, _ = episode(tmp_path / "plain")
    np.testing.assert_array_equal(own.frames, plain.frames)  # the env's own frames are untouched
    assert own.twin_frames.shape == own.frames.shape and abs(own.twin_frames.astype(float) - own.frames).mean() > 5
    assert own_line["twin_driven"] is False and "twin_driven" not in read_attempts(tmp_path / "plain")[0]
    own, _ = episode(tmp_path / "own", twin_look="texture:marked=1")  # a rerun: nothing to do, nothing shown
    assert not seen
    driven, driven_line = episode(tmp_path / "driven", twin_look="texture:marked=1", twin_drives=1.0)
    assert driven_line["twin_driven"] is True
    np.testing.assert_array_equal(np.stack(seen), driven.twin_frames)  # driven from the twin view
    marked, _ = episode(tmp_path / "marked", scene="texture:marked=1")
    np.testing.assert_array_equal(driven.twin_frames, marked.frames)  # which is the marked scene's own rollout
    np.testing.assert_array_equal(np.stack(seen), marked.frames)
    assert json.loads((tmp_path / "driven" / "demos.json").read_text())["twin_drives"] == 1.0
    with pytest.raises(ValueError, match="twin_look="):
        C.collect(C.CollectConfig(tasks=(2,), episodes=1, noise=0.0, max_steps=3, policy=str(tiny_checkpoint_dir),
                                  twin_look="texture:marked=1,srgb=0.5"), tmp_path / "own")


def test_a_resume_compares_the_recorded_scene_by_meaning_and_refuses_another(tmp_path):
    config = C.CollectConfig(tasks=(2,), scene="texture:srgb=0.5,gain=0.15")
    (tmp_path / C.MANIFEST_FILE).write_text(json.dumps({**config.manifest(), "tasks": [5], "scene": "texture:srgb=0.5,gain=0.15"}))
    C.write_manifest(tmp_path, config, simulator_stack())  # written before texture had `marked`: the same scene
    assert json.loads((tmp_path / C.MANIFEST_FILE).read_text())["tasks"] == [2, 5]
    with pytest.raises(ValueError, match=r"scene='texture:srgb=0.5,gain=0.15'; this run asks 'texture:srgb=0.4"):
        C.write_manifest(tmp_path, C.CollectConfig(tasks=(2,), scene="texture:srgb=0.4,gain=0.15"), simulator_stack())
    with pytest.raises(ValueError, match="noise="):
        C.write_manifest(tmp_path, C.CollectConfig(tasks=(2,), noise=0.3, scene="texture:srgb=0.5,gain=0.15"), simulator_stack())


def test_another_mujoco_is_refused_unless_allowed_and_a_folder_keeps_one_stack(tmp_path, mujoco_317):
    with pytest.raises(SimulatorDrift, match=r"mujoco 3.17.0 \(benchmark: 3.3.2\).*--allow-sim-drift"):
        C.collect(C.CollectConfig(tasks=(2,)), tmp_path / "refused")
    assert not (tmp_path / "refused").exists()  # refused before anything is written
    drifted = simulator_stack()
    C.write_manifest(tmp_path, C.CollectConfig(tasks=(2,)), drifted)
    assert json.loads((tmp_path / C.MANIFEST_FILE).read_text())["simulator"]["mujoco"] == "3.17.0"
    C.write_manifest(tmp_path, C.CollectConfig(tasks=(5,)), drifted)  # the same stack resumes
    with pytest.raises(ValueError, match=r"another stack \(mujoco 3.17.0.*this run is on mujoco 3.3.2"):
        C.write_manifest(tmp_path, C.CollectConfig(tasks=(2,)), {**drifted, "mujoco": "3.3.2"})
    old = tmp_path / "old"  # written before manifests recorded the stack: it resumes, and stays unrecorded
    old.mkdir()
    (old / C.MANIFEST_FILE).write_text(json.dumps(C.CollectConfig(tasks=(2,)).manifest()))
    C.write_manifest(old, C.CollectConfig(tasks=(2,)), drifted)
    assert "simulator" not in json.loads((old / C.MANIFEST_FILE).read_text())


def test_a_dry_run_counts_kept_episodes_per_task_checks_the_folder_and_writes_nothing(tmp_path):
    from ttf_vla.envs.simulator import check_simulator

    def dry_run(config, root=tmp_path):
        before = sorted((p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in tmp_path.rglob("*"))
        try:
            return C.dry_run(config, root)
        finally:
            assert sorted((p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in tmp_path.rglob("*")) == before

    config = C.CollectConfig(tasks=(0, 1), episodes=2)  # attempt cap 4 per task
    assert dry_run(config, tmp_path / "new").endswith("0 of 4 episodes kept (task 0: 0/2, 1: 0/2); 4 to go")
    C.write_manifest(tmp_path, config, check_simulator(False))
    frames = np.zeros((2, 224, 224, 3), np.uint8)
    for seed in (0, 1, 2):  # a kept episode past the plan's two counts for nothing
        write_episode(tmp_path, Episode(frames, np.zeros((2, 7), np.float32), "task 0", 0, seed))
        append_attempt(tmp_path, {"task": 0, "seed": seed, "success": True, "kept": True, "steps": 2, "instruction": "task 0"})
    append_attempt(tmp_path, {"task": 1, "seed": 9, "success": True, "kept": True, "steps": 2, "instruction": "task 1"})  # file gone
    assert dry_run(config).endswith("2 of 4 episodes kept (task 0: 2/2, 1: 0/2); 2 to go")
    for seed in range(10, 14):  # the expert failed task 1 up to its cap
        append_attempt(tmp_path, {"task": 1, "seed": seed, "success": False, "kept": False, "steps": 2, "instruction": "task 1"})
    assert dry_run(config).endswith("(task 0: 2/2, 1: 0/2); done (tasks [1] reached their attempt cap)")
    assert dry_run(C.CollectConfig(tasks=(0, 1, 2), episodes=2)).endswith("2 of 6 episodes kept (task 0: 2/2, 1: 0/2, 2: 0/2); 2 to go (tasks [1] reached their attempt cap)")
    with pytest.raises(ValueError, match="noise="):  # refused as the real run refuses it
        dry_run(C.CollectConfig(tasks=(0, 1), episodes=2, noise=0.3))
