import json

import numpy as np
import pytest

from ttf_vla.demos.store import MANIFEST_FILE, Episode, append_attempt, write_episode

INSTRUCTIONS = ("pick up the butter and place it in the basket", "pick up the ketchup and place it in the basket")


def write_fake_demos(root, episodes_per_task: int = 3, steps: int = 6, seed: int = 0):
    """Random frames and actions in the collector's layout (LIBERO convention: gripper -1 open, +1 close)."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    (root / MANIFEST_FILE).write_text(json.dumps({"format": 1, "suite": "libero_object"}))
    for task, text in enumerate(INSTRUCTIONS):
        for k in range(episodes_per_task):
            actions = np.zeros((steps, 7), np.float32)
            actions[:, :3] = rng.uniform(-0.9, 0.9, (steps, 3))
            actions[:, 6] = np.where(np.arange(steps) < steps // 2, -1.0, 1.0)
            frames = rng.integers(0, 256, (steps, 224, 224, 3), dtype=np.uint8)
            write_episode(root, Episode(frames, actions, text, task, k))
            append_attempt(root, {"task": task, "seed": k, "success": True, "kept": True, "steps": steps, "instruction": text})
    return root


@pytest.fixture
def fake_demos(tmp_path):
    return write_fake_demos(tmp_path / "demos")
