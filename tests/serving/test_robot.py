"""The fixed-rate control loop, the LIBERO robot, and the whole loop camera -> HTTP -> policy -> robot."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from ttf_vla.serving.robot import LiberoRobot, run_control_loop

KEY = "libero_object_no_noops"


class FrameRobot:
    """A robot whose camera plays back frames; done after `done_after` actions."""

    instruction = "pick up the ketchup"

    def __init__(self, frames, done_after: int | None = None):
        self.frames, self.done_after = frames, done_after
        self.actions: list[np.ndarray] = []
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1
        self.actions = []

    def observe(self, cameras, proprio):
        frame = self.frames[len(self.actions) % len(self.frames)]
        return {camera: frame for camera in cameras}, np.zeros(8) if proprio else None

    def apply(self, action) -> bool:
        self.actions.append(np.asarray(action))
        return self.done_after is not None and len(self.actions) >= self.done_after

    def close(self) -> None:
        pass


class FakeClock:
    """Time moves only when the loop works (`cost` per policy call) or sleeps."""

    def __init__(self):
        self.now = 0.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


class SlowPolicy:
    """A policy of the interface whose queries cost `costs` seconds each; its chunks' actions count up."""

    cameras, proprio_dim = ("primary",), 0

    def __init__(self, clock: FakeClock, costs: list[float], chunk_size: int = 1, execute: int = 1):
        self.clock, self.costs, self.resets, self.calls = clock, list(costs), 0, []
        self.chunk_size, self.execute = chunk_size, execute

    def infer(self, observation):
        self.calls.append((observation.instruction, observation.unnorm_key))
        self.clock.now += self.costs.pop(0)
        start = 10 * len(self.calls)
        return np.arange(start, start + self.chunk_size, dtype=float)[:, None] * np.ones(7)

    def reset(self):
        self.resets += 1


def test_loop_keeps_the_rate_and_logs_overruns(caplog, moving_frames):
    clock = FakeClock()
    policy = SlowPolicy(clock, [0.05, 0.25, 0.05, 0.05])  # the second step takes longer than 200 ms
    robot = FrameRobot(moving_frames)
    with caplog.at_level(logging.WARNING, logger="ttf_vla.robot"):
        result = run_control_loop(robot, policy, hz=5.0, max_steps=4, unnorm_key=KEY, clock=clock, sleep=clock.sleep)
    assert result.steps == 4 and not result.done and result.overruns == 1 and result.period_ms == 200.0
    assert [t.overrun for t in result.ticks] == [False, True, False, False]
    # No sleep after the late step (and no burst to catch up), none after the last one.
    assert clock.sleeps == pytest.approx([0.15, 0.15])
    assert clock.now == pytest.approx(0.05 + 0.15 + 0.25 + 0.05 + 0.15 + 0.05)
    assert "step 1 overran: 250.0 ms > 200.0 ms period" in caplog.text
    assert policy.calls == [("pick up the ketchup", KEY)] * 4 and policy.resets == 1 and robot.resets == 1
    summary = result.summary()
    assert summary["median_act_ms"] == pytest.approx(50.0) and summary["overruns"] == 1
    assert summary["act_tail_ms"]["max"] == pytest.approx(250.0) and summary["act_tail_ms"]["p50"] == pytest.approx(50.0)


def test_loop_runs_each_chunks_first_execute_actions_then_asks_again(moving_frames):
    clock = FakeClock()
    policy = SlowPolicy(clock, [0.01] * 3, chunk_size=8, execute=3)
    robot = FrameRobot(moving_frames)
    result = run_control_loop(robot, policy, hz=None, max_steps=7, unnorm_key=KEY, clock=clock, sleep=clock.sleep)
    assert [a[0] for a in robot.actions] == [10, 11, 12, 20, 21, 22, 30] and len(policy.calls) == 3
    assert [t.query for t in result.ticks] == [True, False, False, True, False, False, True]
    assert result.summary()["queries"] == 3 and result.summary()["act_tail_ms"]["max"] == pytest.approx(10.0)


def test_loop_stops_when_the_robot_is_done(moving_frames):
    clock = FakeClock()
    robot = FrameRobot(moving_frames, done_after=2)
    result = run_control_loop(robot, SlowPolicy(clock, [0.01] * 5), hz=None, max_steps=5, clock=clock, sleep=clock.sleep)
    assert result.done and result.steps == 2 and clock.sleeps == [] and result.period_ms is None
    with pytest.raises(ValueError, match="hz must be > 0"):
        run_control_loop(robot, SlowPolicy(clock, []), hz=0)


class FakeLiberoEnv:
    instruction = "put the bowl on the plate"

    def __init__(self):
        rng = np.random.default_rng(0)
        self.image = rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8)
        self.steps, self.closed, self.reset_with = [], False, None

    def reset(self, init_state_index):
        self.reset_with = init_state_index
        return {"agentview_image": self.image}

    def step(self, action):
        self.steps.append(np.asarray(action))
        return {"agentview_image": self.image}, len(self.steps) >= 3

    def frame(self, obs):
        return obs["agentview_image"]

    def close(self):
        self.closed = True


def test_libero_robot_processes_frames_and_actions_as_openvla():
    from ttf_vla.envs.preprocess import postprocess_action, preprocess_libero_frame

    env = FakeLiberoEnv()
    robot = LiberoRobot("libero_goal", 0, init_state_index=4, env=env)
    robot.reset()
    assert env.reset_with == 4 and robot.instruction == env.instruction
    images, proprio = robot.observe(("primary",), False)
    image = images["primary"]
    np.testing.assert_array_equal(image, preprocess_libero_frame(env.image, center_crop=True))
    assert proprio is None
    with pytest.raises(ValueError, match="LIBERO renders the cameras primary, wrist; the policy reads left"):
        robot.observe(("left",), False)
    assert image.shape == (224, 224, 3) and image.dtype == np.uint8
    action = np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.1, 0.9])  # OpenVLA: gripper 0.9 = open
    assert robot.apply(action) is False
    np.testing.assert_array_equal(env.steps[-1], postprocess_action(action))
    assert env.steps[-1][-1] == -1.0  # LIBERO: -1 = open
    robot.close()
    assert env.closed


def test_libero_robot_runs_openpis_protocol_for_a_pi0():
    from ttf_vla.envs.protocols import resize_with_pad

    env = FakeLiberoEnv()
    robot = LiberoRobot("libero_goal", 0, env=env, center_crop=None, protocol="openpi")
    robot.reset()
    images, _ = robot.observe(("primary",), False)
    np.testing.assert_array_equal(images["primary"], resize_with_pad(np.ascontiguousarray(env.image[::-1, ::-1]), 224, 224))
    action = np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.1, 0.37])  # pi0 answers in LIBERO's units: stepped as it is
    robot.apply(action)
    np.testing.assert_array_equal(env.steps[-1], action)
    with pytest.raises(ValueError, match="the openpi LIBERO protocol has no centre crop"):
        LiberoRobot("libero_goal", 0, env=env, center_crop=True, protocol="openpi")


def test_whole_loop_over_http_matches_the_policy_in_process(tiny_checkpoint, moving_frames):
    pytest.importorskip("fastapi")
    from ttf_vla.serving.client import PolicyClient
    from ttf_vla.policies import OpenVLAPolicy
    from ttf_vla.serving.server import create_app, serve_in_thread

    reference = OpenVLAPolicy(tiny_checkpoint, setting="real-robot")
    expected = [reference.act(f, FrameRobot.instruction, KEY) for f in moving_frames[:3]]
    with serve_in_thread(create_app(tiny_checkpoint, "real-robot")) as url:
        client = PolicyClient(url, session="loop")
        robot = FrameRobot(moving_frames)
        result = run_control_loop(robot, client, hz=50.0, max_steps=3, unnorm_key=KEY)
        info = client.session_info()
    assert result.steps == 3 and len(result.ticks) == 3
    np.testing.assert_array_equal(np.stack(robot.actions), np.stack(expected))
    assert info["step"] == 3 and info["stats"]["keyframes"] == 1
    assert info["last"]["reused"] == reference.last.to_json()["reused"]


@pytest.mark.slow
def test_libero_task_as_the_robot_end_to_end(tiny_checkpoint):
    """camera (LIBERO render) -> HTTP -> policy -> action -> LIBERO step, at 5 Hz."""
    pytest.importorskip("libero")
    pytest.importorskip("fastapi")
    from ttf_vla.serving.client import PolicyClient
    from ttf_vla.serving.server import create_app, serve_in_thread

    robot = LiberoRobot("libero_object", 0, init_state_index=0)
    try:
        with serve_in_thread(create_app(tiny_checkpoint, "real-robot")) as url:
            client = PolicyClient(url, session="libero-object-0")
            result = run_control_loop(robot, client, hz=5.0, max_steps=4, unnorm_key=KEY)
            info = client.session_info()
    finally:
        robot.close()
    assert result.steps == 4 and not result.done  # random weights do not solve the task in 4 steps
    assert info["step"] == 4 and info["instruction"] == robot.instruction and info["stats"]["keyframes"] == 2  # K = 3
    assert all(t.act_ms > 0 and t.apply_ms > 0 for t in result.ticks)


def test_robot_command_runs_settings_in_process_and_counts_overruns_per_setting(tiny_checkpoint_dir, moving_frames, monkeypatch, capsys):
    from ttf_vla.serving import commands, robot

    made = []
    monkeypatch.setattr(robot, "LiberoRobot", lambda *args, **kwargs: made.append(FrameRobot(moving_frames)) or made[-1])
    code = commands.main(["robot", "--checkpoint", str(tiny_checkpoint_dir), "--ttf", "off,libero:K=2", "--hz", "1000",
                          "--max-steps", "3", "--episodes", "2", "--unnorm-key", KEY])
    out = capsys.readouterr().out
    assert code == 0 and len(made) == 1 and made[0].resets == 4  # one robot, 2 settings x 2 episodes
    assert "off: episode 1 (init state 1)" in out and "libero:K=2: episode 0" in out
    order = [line.split(" (")[0] for line in out.splitlines() if ": episode " in line]
    assert order == ["off: episode 0", "libero:K=2: episode 0", "off: episode 1", "libero:K=2: episode 1"]  # in turn
    assert "  off: 6 of 6 steps overran" in out and "  libero:K=2: 6 of 6 steps overran" in out  # a 1 ms period
    code = commands.main(["robot", "--checkpoint", str(tiny_checkpoint_dir), "--ttf", "libero:K=0", "--unnorm-key", KEY])
    assert code == 2 and "keyframe (K) must be an integer >= 1" in capsys.readouterr().err


def test_an_oft_server_drives_the_loop_through_the_interface(moving_frames):
    """Two cameras, the proprio and 8-action chunks over HTTP, declared by the server: the loop queries every
    8 ticks and runs the chunks the in-process policy answers."""
    pytest.importorskip("fastapi")
    from ttf_vla.models.oft import random_oft_checkpoint
    from ttf_vla.policies import Observation, OFTPolicy
    from ttf_vla.serving.client import PolicyClient
    from ttf_vla.serving.server import create_app, serve_in_thread

    checkpoint = random_oft_checkpoint("tiny", seed=0)
    reference = OFTPolicy(checkpoint, setting="libero")
    frames = [moving_frames[0], moving_frames[1]]
    expected = [reference.infer(Observation({"primary": f, "wrist": f}, FrameRobot.instruction, np.zeros(8), KEY))
                for f in frames]
    robot = FrameRobot([frames[0]] * 8 + [frames[1]] * 8)
    with serve_in_thread(create_app(checkpoint, "libero", center_crop=False)) as url:
        client = PolicyClient(url, session="oft-loop")
        assert (client.cameras, client.proprio_dim, client.chunk_size, client.execute) == (("primary", "wrist"), 8, 8, 8)
        result = run_control_loop(robot, client, hz=None, max_steps=16, unnorm_key=KEY)
        info = client.session_info()
    assert result.summary()["queries"] == 2 and info["step"] == 2
    np.testing.assert_allclose(np.stack(robot.actions), np.concatenate(expected), atol=1e-6, rtol=0)
