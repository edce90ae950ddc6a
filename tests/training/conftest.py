import json

import numpy as np
import pytest

from ttf_vla.demos.store import MANIFEST_FILE, Episode, append_attempt, write_episode

INSTRUCTIONS = ("pick up the butter and place it in the basket", "pick up the ketchup and place it in the basket")


def write_fake_demos(root, episodes_per_task: int = 3, steps: int = 6, seed: int = 0, wrist: bool = False,
                     twin: bool = False):
    """Random frames and actions in the collector's layout (LIBERO convention: gripper -1 open, +1 close);
    `wrist`: format 2, with wrist frames and proprio (OpenVLA-OFT's inputs); `twin`: twin frames, the same
    frames darker and redder (a stand-in for a twin look)."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    manifest = {"format": 2 if wrist else 1, "suite": "libero_object"}
    if twin:
        manifest["twin_look"] = "texture:srgb=0,gain=0,marked=1"
    (root / MANIFEST_FILE).write_text(json.dumps(manifest))
    for task, text in enumerate(INSTRUCTIONS):
        for k in range(episodes_per_task):
            actions = np.zeros((steps, 7), np.float32)
            actions[:, :3] = rng.uniform(-0.9, 0.9, (steps, 3))
            actions[:, 6] = np.where(np.arange(steps) < steps // 2, -1.0, 1.0)
            frames = rng.integers(0, 256, (steps, 224, 224, 3), dtype=np.uint8)
            extra = {}
            if wrist:
                extra = dict(wrist_frames=rng.integers(0, 256, (steps, 224, 224, 3), dtype=np.uint8),
                             proprio=rng.uniform(-0.3, 0.3, (steps, 8)).astype(np.float32))
            if twin:
                extra["twin_frames"] = (frames * np.array([0.9, 0.6, 0.5])).astype(np.uint8)
            write_episode(root, Episode(frames, actions, text, task, k, **extra))
            append_attempt(root, {"task": task, "seed": k, "success": True, "kept": True, "steps": steps, "instruction": text})
    return root


@pytest.fixture
def fake_demos(tmp_path):
    return write_fake_demos(tmp_path / "demos")


@pytest.fixture
def fake_oft_demos(tmp_path):
    return write_fake_demos(tmp_path / "oft-demos", wrist=True)


@pytest.fixture
def resumed_equals_whole():
    """`check(trainer_type, demos, tmp_path, config)`: train `config` in one go and, in `split`, stopped after
    its first step, killed in the middle of logging a step after one it did not save, and resumed; asserts the
    same model and returns the split run's log lines."""
    return _resumed_equals_whole


def _resumed_equals_whole(trainer_type, demos, tmp_path, config) -> list[dict]:
    import torch

    from ttf_vla.training import train
    from ttf_vla.training.trainer import LOG_FILE

    train(demos, tmp_path / "whole", config)
    first = trainer_type(demos, tmp_path / "split", config)
    first.train(max_minutes=0.0)  # stops (and saves) at the first log line
    assert first.step == 1
    with (tmp_path / "split" / LOG_FILE).open("a") as log:  # a kill after a log line, before the next save,
        log.write(json.dumps({"step": 2, "loss": 1.0}) + "\n" + '{"step": 3, "lo')  # in the middle of the next one
    resumed = trainer_type(demos, tmp_path / "split", config)
    assert resumed.step == 1
    resumed.train()
    whole = torch.load(tmp_path / "whole" / "train_state.pt", weights_only=False)["model"]
    split = torch.load(tmp_path / "split" / "train_state.pt", weights_only=False)["model"]
    assert all(torch.equal(whole[k], split[k]) for k in whole)
    return [json.loads(line) for line in (tmp_path / "split" / LOG_FILE).read_text().splitlines()]
