import json

import numpy as np
import pytest

from ttf_vla.demos.collect import summarize, summary_table
from ttf_vla.demos.store import (
    ATTEMPTS_FILE,
    MANIFEST_FILE,
    Episode,
    append_attempt,
    episode_file,
    kept_episodes,
    read_attempts,
    read_episode,
    write_episode,
)


def _episode(task=0, seed=3, steps=4):
    rng = np.random.default_rng(seed)
    return Episode(rng.integers(0, 256, (steps, 224, 224, 3), dtype=np.uint8), rng.normal(size=(steps, 7)).astype(np.float32),
                   "pick up the milk and place it in the basket", task, seed)


def test_episode_round_trip(tmp_path):
    episode = _episode()
    path = write_episode(tmp_path, episode)
    assert path == episode_file(tmp_path, 0, 3) and not list(path.parent.glob("*partial*"))
    back = read_episode(path)
    assert np.array_equal(back.frames, episode.frames) and np.array_equal(back.actions, episode.actions)
    assert (back.instruction, back.task, back.seed) == (episode.instruction, 0, 3)


def test_wrist_frames_and_proprio_round_trip_and_can_be_left_unread(tmp_path):
    episode = _episode()
    rng = np.random.default_rng(9)
    episode.wrist_frames = rng.integers(0, 256, episode.frames.shape, dtype=np.uint8)
    episode.proprio = rng.normal(size=(4, 8)).astype(np.float32)
    path = write_episode(tmp_path, episode)
    back = read_episode(path)
    assert np.array_equal(back.wrist_frames, episode.wrist_frames) and np.array_equal(back.proprio, episode.proprio)
    assert read_episode(path, wrist=False).wrist_frames is None
    labels = read_episode(path, frames=False)  # a first pass over many episodes: no frame decompressed
    assert labels.frames is None and labels.wrist_frames is None and np.array_equal(labels.proprio, episode.proprio)
    assert np.array_equal(labels.actions, episode.actions)
    assert read_episode(write_episode(tmp_path / "old", _episode())).proprio is None  # a format-1 episode still reads
    np.savez(tmp_path / "bad.npz", frames=episode.frames, actions=episode.actions, instruction=np.array("a"), task=np.array(0),
             seed=np.array(0), wrist_frames=episode.wrist_frames[:2], proprio=episode.proprio)
    with pytest.raises(ValueError, match="wrist_frames must be"):
        read_episode(tmp_path / "bad.npz")
    np.savez(tmp_path / "bad2.npz", frames=episode.frames, actions=episode.actions, instruction=np.array("a"), task=np.array(0),
             seed=np.array(0), proprio=episode.proprio[:, :7])
    with pytest.raises(ValueError, match=r"proprio must be \[T, 8\]"):
        read_episode(tmp_path / "bad2.npz")
    with pytest.raises(ValueError, match=r"proprio must be \[T, 8\]"):
        read_episode(tmp_path / "bad2.npz", frames=False)


def test_collect_refuses_to_extend_a_folder_of_another_format(tmp_path):
    from ttf_vla.demos.collect import CollectConfig, collect

    (tmp_path / MANIFEST_FILE).write_text(json.dumps({"format": 1, "suite": "libero_object", "tasks": [0]}))
    with pytest.raises(ValueError, match="format 1 .*format 2"):
        collect(CollectConfig(tasks=(0,), episodes=1), tmp_path)


def test_bad_episode_files_are_named(tmp_path):
    np.savez(tmp_path / "x.npz", frames=np.zeros((2, 8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="missing actions"):
        read_episode(tmp_path / "x.npz")
    np.savez(tmp_path / "y.npz", frames=np.zeros((2, 8, 8, 3), np.uint8), actions=np.zeros((3, 7)), instruction=np.array("a"),
             task=np.array(0), seed=np.array(0))
    with pytest.raises(ValueError, match=r"\[T, 7\]"):
        read_episode(tmp_path / "y.npz")


def test_attempts_survive_a_torn_line_and_vouch_for_files(tmp_path):
    (tmp_path / MANIFEST_FILE).write_text("{}")
    write_episode(tmp_path, _episode(seed=1))
    append_attempt(tmp_path, {"task": 0, "seed": 1, "success": True, "kept": True, "steps": 4, "instruction": "a"})
    append_attempt(tmp_path, {"task": 0, "seed": 2, "success": False, "kept": False, "steps": 280, "instruction": "a"})
    with (tmp_path / ATTEMPTS_FILE).open("a") as f:
        f.write('{"task": 0, "se')  # killed mid-write
    assert [a["seed"] for a in read_attempts(tmp_path)] == [1, 2]
    append_attempt(tmp_path, {"task": 0, "seed": 3, "success": False, "kept": False, "steps": 280, "instruction": "a"})
    assert [a["seed"] for a in read_attempts(tmp_path)] == [1, 2, 3]  # not glued onto the torn line
    assert kept_episodes(tmp_path) == [episode_file(tmp_path, 0, 1)]
    summary = summarize(tmp_path)
    assert summary[0]["attempts"] == 3 and summary[0]["success_rate"] == 1 / 3 and summary[0]["frames"] == 4
    assert "| 0 | a | 3 | 33% | 1 | 4 | 4 |" in summary_table(summary)
    episode_file(tmp_path, 0, 1).unlink()
    with pytest.raises(FileNotFoundError, match="missing"):
        kept_episodes(tmp_path)


def test_kept_episodes_needs_the_manifest(tmp_path):
    with pytest.raises(FileNotFoundError, match="ttf-vla demos collect"):
        kept_episodes(tmp_path)
