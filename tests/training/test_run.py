import pytest

from ttf_vla.training import TrainConfig, Trainer, train
from ttf_vla.training.run import dry_run

from .conftest import write_fake_demos

CONFIG = TrainConfig(size="tiny", steps=4, batch_size=4, save_every=2, log_every=1, warmup=2, val_every_nth_episode=0, threads=1)


def _files(root):
    return sorted((p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in root.rglob("*"))


def test_a_dry_run_says_new_saved_or_done_checks_a_resume_and_writes_nothing(fake_demos, tmp_path):
    out = tmp_path / "run"
    assert dry_run(fake_demos, out, CONFIG) == f"{out}: not started; 4 steps to train from random weights"
    assert not out.exists()
    Trainer(fake_demos, out, CONFIG).train(max_minutes=0.0)  # saved at its first log step
    more = write_fake_demos(tmp_path / "more", episodes_per_task=1, seed=1)
    before = _files(tmp_path)
    assert dry_run(fake_demos, out, CONFIG) == f"{out}: saved at step 1 of 4; 3 steps to go (rerun to resume)"
    with pytest.raises(ValueError, match="different settings.*lr"):  # refused as the real resume refuses it
        dry_run(fake_demos, out, TrainConfig(**{**CONFIG.__dict__, "lr": 1e-2}))
    with pytest.raises(ValueError, match="other demonstrations"):
        dry_run([fake_demos, more], out, CONFIG)
    assert _files(tmp_path) == before
    train(fake_demos, out, CONFIG)
    assert dry_run(fake_demos, out, CONFIG) == f"{out}: done, trained to step 4 on these demonstrations"
    longer = TrainConfig(**{**CONFIG.__dict__, "steps": 6})  # a finished run trained further resumes from its state
    assert dry_run(fake_demos, out, longer) == f"{out}: saved at step 4 of 6; 2 steps to go (rerun to resume)"
