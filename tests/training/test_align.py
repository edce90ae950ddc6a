import json
from pathlib import Path

import pytest
import torch

from ttf_vla.models.checkpoints import weights_fingerprint
from ttf_vla.models.openvla import load_checkpoint
from ttf_vla.training import TrainConfig, train
from ttf_vla.training.align import TEACHER_FILE, AlignTrainer
from ttf_vla.training.trainer import CHECKPOINT_DIR, INFO_FILE, LOG_FILE

from .conftest import write_fake_demos

BASE = dict(size="tiny", steps=4, batch_size=4, save_every=2, log_every=1, warmup=2, val_every_nth_episode=3, threads=1)
STILL = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0)


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    root = tmp_path_factory.mktemp("teacher")
    train(write_fake_demos(root / "demos"), root / "run", TrainConfig(**BASE))
    return str(root / "run" / CHECKPOINT_DIR)


@pytest.fixture
def pairs(tmp_path):
    return write_fake_demos(tmp_path / "pairs", seed=1, twin=True)


def align_config(teacher, **changes):
    return TrainConfig(**{**BASE, **STILL, "align_to": teacher, **changes})


def test_the_student_starts_as_the_teacher_learns_with_its_towers_alone_and_keeps_its_statistics(teacher, pairs, tmp_path):
    trainer = AlignTrainer(pairs, tmp_path / "run", align_config(teacher))
    assert trainer.config.init == teacher
    assert trainer.rows_per_step() == 4 + 2  # samples_per_s counts the clean half too
    # On the clean frames the student is the teacher: its own answers, exactly (greedy tokens, distributions).
    every = torch.arange(len(trainer.data))
    with torch.no_grad():
        error, kl, agree = trainer.distance(every, trainer.data.frames)
        drift_error, drift_kl, _ = trainer.distance(every, trainer.data.twin_frames)
    assert float(error) < 1e-6 and float(kl) < 1e-3 and float(agree) == 1.0
    assert float(drift_error) > 1e-3 and float(drift_kl) > float(kl)
    trainer.train()
    before, after = load_checkpoint(teacher, dtype=torch.float32), load_checkpoint(tmp_path / "run" / CHECKPOINT_DIR, dtype=torch.float32)
    assert after.norm_stats == before.norm_stats  # not the pairs' own actions' statistics: the decoder is the teacher's
    old, new = before.model.state_dict(), after.model.state_dict()
    moved = {k for k in old if not torch.equal(old[k], new[k])}
    assert moved and all(k.startswith(("vision_backbone.", "projector.")) for k in moved)
    info = json.loads((tmp_path / "run" / INFO_FILE).read_text())
    # Inputs are named relative to the run's folder (no machine's folders), the weights by their fingerprint.
    run = tmp_path / "run"
    assert not Path(info["align"]["teacher"]).is_absolute() and (run / info["align"]["teacher"]).resolve() == Path(teacher).resolve()
    assert info["config"]["init"] == info["config"]["align_to"] == info["align"]["teacher"]
    assert info["weights"] == {"init": weights_fingerprint(teacher), "align_to": weights_fingerprint(teacher)}
    [(folder, look)] = info["align"]["twin_looks"].items()
    assert (run / folder).resolve() == Path(pairs).resolve() and look == "texture:srgb=0,gain=0,marked=1"
    assert list(info["data"]["simulators"]) == info["data"]["folders"] == [folder]
    assert not (tmp_path / "run" / TEACHER_FILE).exists()  # a finished run drops its cache
    line = json.loads((tmp_path / "run" / LOG_FILE).read_text().splitlines()[1])
    assert {"drift_agree", "val_drift_agree", "val_clean_agree", "val_drift_kl", "val_clean_error"} <= set(line)


def test_alignment_brings_the_twin_looks_answers_to_the_teachers(teacher, pairs, tmp_path):
    config = align_config(teacher, steps=30, lr=3e-3, warmup=3, log_every=30, save_every=30)
    trainer = AlignTrainer(pairs, tmp_path / "run", config)
    start = trainer.validate()
    trainer.train()
    end = json.loads((tmp_path / "run" / LOG_FILE).read_text().splitlines()[-1])
    assert end["val_drift_kl"] < 0.5 * start["val_drift_kl"] and end["val_drift_error"] < 0.5 * start["val_drift_error"]


def test_resuming_gives_the_same_model_and_reuses_the_teachers_answers(teacher, pairs, tmp_path, resumed_equals_whole,
                                                                       monkeypatch):
    from ttf_vla.training import align

    lines = resumed_equals_whole(AlignTrainer, pairs, tmp_path, align_config(teacher))
    assert [line["step"] for line in lines] == [1, 2, 3, 4]
    first = AlignTrainer(pairs, tmp_path / "again", align_config(teacher))  # answers the teacher, and caches it
    monkeypatch.setattr(align, "patch_tokens", None)  # a second answer would fail
    again = AlignTrainer(pairs, tmp_path / "again", align_config(teacher))
    assert torch.equal(again.logp, first.logp) and torch.equal(again.tokens, first.tokens)


def test_alignment_is_refused_without_twin_frames_with_jitter_or_on_oft(teacher, tmp_path):
    plain = write_fake_demos(tmp_path / "plain")
    with pytest.raises(ValueError, match="--twin-look"):
        AlignTrainer(plain, tmp_path / "run", align_config(teacher))
    with pytest.raises(ValueError, match="--brightness 0 --contrast 0"):
        TrainConfig(**{**BASE, "align_to": teacher})
    with pytest.raises(ValueError, match="arch 'oft'"):
        align_config(teacher, arch="oft")
    with pytest.raises(ValueError, match="align_to"):  # a resume may not change the teacher
        train(write_fake_demos(tmp_path / "pairs", twin=True), tmp_path / "other", align_config(teacher, steps=2, save_every=1))
        AlignTrainer(tmp_path / "pairs", tmp_path / "other",
                     align_config(teacher, align_to=str(tmp_path / "other" / CHECKPOINT_DIR), init=teacher))
