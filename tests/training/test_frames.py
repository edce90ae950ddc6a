"""Frames stacked for training: in memory or memory-mapped, the episodes' own in order; a cache is reopened
only for its own episodes, and goes when the run is finished."""

import numpy as np
import pytest
import torch

import ttf_vla.training.frames as frames_module
from ttf_vla.demos.store import kept_episodes, read_episode
from ttf_vla.training import OFTTrainer, TrainConfig, Trainer
from ttf_vla.training.data import episodes_digest
from ttf_vla.training.frames import stack_frames
from ttf_vla.training.trainer import FRAMES_DIR

CAMERAS = ("frames", "wrist_frames")


def episodes_of(root):
    paths = kept_episodes(root)
    return paths, [len(read_episode(p, frames=False).actions) for p in paths], episodes_digest(paths)


def test_stacked_frames_are_the_episodes_own_in_memory_and_memory_mapped(fake_oft_demos, tmp_path):
    paths, lengths, digest = episodes_of(fake_oft_demos)
    episodes = [read_episode(p) for p in paths]
    in_memory = stack_frames(paths, lengths, CAMERAS, digest)
    mapped = stack_frames(paths, lengths, CAMERAS, digest, cache=tmp_path / "cache")
    for camera in CAMERAS:
        expected = torch.from_numpy(np.concatenate([getattr(e, camera) for e in episodes]))
        assert torch.equal(in_memory[camera], expected) and torch.equal(mapped[camera], expected)
        assert (tmp_path / "cache" / f"{camera}-{digest}.npy").is_file()
    assert not list((tmp_path / "cache").glob("*.partial"))
    mapped["frames"][0] = 0  # copy-on-write: the file keeps the episode's frame
    reopened = stack_frames(paths, lengths, CAMERAS, digest, cache=tmp_path / "cache")
    assert torch.equal(reopened["frames"][0], torch.from_numpy(episodes[0].frames[0]))


def test_a_cache_of_the_same_episodes_is_reopened_without_reading_them(fake_oft_demos, tmp_path, monkeypatch):
    paths, lengths, digest = episodes_of(fake_oft_demos)
    first = stack_frames(paths, lengths, CAMERAS, digest, cache=tmp_path / "cache")

    def unread(*args, **kwargs):
        raise AssertionError("an episode was read again")

    monkeypatch.setattr(frames_module, "read_episode", unread)
    again = stack_frames(paths, lengths, CAMERAS, digest, cache=tmp_path / "cache")
    assert all(torch.equal(first[c], again[c]) for c in CAMERAS)
    with pytest.raises(AssertionError, match="read again"):  # other episodes: another digest
        stack_frames(paths[1:], lengths[1:], CAMERAS, episodes_digest(paths[1:]), cache=tmp_path / "cache")
    with pytest.raises(AssertionError, match="read again"):  # a file of another length is not taken
        stack_frames(paths, [n + 1 for n in lengths], CAMERAS, digest, cache=tmp_path / "cache")


def test_a_new_digest_replaces_the_old_files_and_a_half_written_one_is_never_taken(fake_oft_demos, tmp_path):
    paths, lengths, digest = episodes_of(fake_oft_demos)
    stack_frames(paths, lengths, ("frames",), digest, cache=tmp_path / "cache")
    fewer = stack_frames(paths[:2], lengths[:2], ("frames",), episodes_digest(paths[:2]), cache=tmp_path / "cache")
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [f"frames-{episodes_digest(paths[:2])}.npy"]
    assert len(fewer["frames"]) == sum(lengths[:2])
    # A kill mid-write leaves only the .partial file, which a rerun writes again.
    (tmp_path / "cache" / f"frames-{digest}.npy.partial").write_bytes(b"torn")
    whole = stack_frames(paths, lengths, ("frames",), digest, cache=tmp_path / "cache")
    assert len(whole["frames"]) == sum(lengths) and not list((tmp_path / "cache").glob("*.partial"))


def test_missing_frames_and_unknown_cameras_are_refused(fake_demos, tmp_path):
    paths, lengths, digest = episodes_of(fake_demos)
    with pytest.raises(ValueError, match="holds no wrist frames, which this training reads"):
        stack_frames(paths, lengths, CAMERAS, digest)
    with pytest.raises(ValueError, match="unknown cameras \\['depth'\\]; an episode holds frames, wrist_frames"):
        stack_frames(paths, lengths, ("depth",), digest)
    with pytest.raises(ValueError, match="holds 6 third-person frames for 7 actions"):
        stack_frames(paths, [n + 1 for n in lengths], ("frames",), digest)


@pytest.mark.parametrize("trainer_type, demos", [(Trainer, "fake_demos"), (OFTTrainer, "fake_oft_demos")])
def test_a_run_keeps_its_frame_files_while_it_trains_and_drops_them_when_finished(trainer_type, demos, tmp_path, request):
    demos = request.getfixturevalue(demos)
    config = TrainConfig(arch="oft" if trainer_type is OFTTrainer else "openvla", size="tiny", steps=2, batch_size=2,
                         save_every=1, log_every=1, warmup=1, threads=1)
    stopped = trainer_type(demos, tmp_path / "run", config)
    stopped.train(max_minutes=0.0)
    cameras = {"frames"} | ({"wrist_frames"} if trainer_type is OFTTrainer else set())
    assert {p.name.split("-")[0] for p in (tmp_path / "run" / FRAMES_DIR).glob("*.npy")} == cameras
    trainer_type(demos, tmp_path / "run", config).train()
    assert not (tmp_path / "run" / FRAMES_DIR).exists()
