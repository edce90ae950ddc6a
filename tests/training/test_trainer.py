import json

import numpy as np
import pytest
import torch

from ttf_vla.models.openvla import load_checkpoint
from ttf_vla.policies import OpenVLAPolicy
from ttf_vla.training import TrainConfig, Trainer, train
from ttf_vla.training.trainer import CHECKPOINT_DIR, LOG_FILE

CONFIG = TrainConfig(size="tiny", steps=4, batch_size=4, save_every=2, log_every=1, warmup=2, val_every_nth_episode=3, threads=1)


def test_resuming_gives_the_same_model_as_one_run(fake_demos, tmp_path, resumed_equals_whole):
    lines = resumed_equals_whole(Trainer, fake_demos, tmp_path, CONFIG)
    assert [l["step"] for l in lines] == [1, 2, 3, 4] and "val_token_acc" in lines[1]


def test_resume_refuses_other_settings(fake_demos, tmp_path):
    train(fake_demos, tmp_path / "run", CONFIG)
    with pytest.raises(ValueError, match="lr"):
        Trainer(fake_demos, tmp_path / "run", TrainConfig(**{**CONFIG.__dict__, "lr": 1e-2}))


def test_training_fits_a_small_set(fake_demos, tmp_path):
    config = TrainConfig(size="tiny", steps=40, batch_size=8, lr=3e-3, warmup=5, save_every=40, log_every=10,
                         val_every_nth_episode=0, crop_scale=1.0, threads=1)
    trainer = Trainer(fake_demos, tmp_path / "fit", config)
    trainer.train()
    lines = [json.loads(l) for l in (tmp_path / "fit" / LOG_FILE).read_text().splitlines()]
    assert lines[-1]["loss"] < 0.5 * lines[0]["loss"]
    assert lines[-1]["token_acc"] > lines[0]["token_acc"]


def test_checkpoint_loads_and_acts_with_the_data_statistics(fake_demos, tmp_path):
    train(fake_demos, tmp_path / "run", CONFIG)
    checkpoint = load_checkpoint(tmp_path / "run" / CHECKPOINT_DIR, dtype=torch.float32)
    assert list(checkpoint.norm_stats) == ["libero_object_no_noops"]
    assert next(iter(checkpoint.model.parameters())).dtype == torch.float32
    action = OpenVLAPolicy(checkpoint, setting="off").act(np.zeros((224, 224, 3), np.uint8), "pick up the butter and place it in the basket")
    assert action.shape == (7,) and np.all(np.isfinite(action))
    info = json.loads((tmp_path / "run" / "train.json").read_text())
    assert info["step"] == 4 and info["data"]["episodes"] == 6 and info["data"]["val_samples"] > 0


def test_config_is_checked():
    with pytest.raises(ValueError, match="size"):
        TrainConfig(size="huge")
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="precision must be one of fp32, bf16"):
        TrainConfig(precision="fp16")
    with pytest.raises(ValueError, match="comma-separated task indices"):
        TrainConfig(tasks="ketchup")
    assert TrainConfig(tasks="2, 4,9").task_list() == (2, 4, 9) and TrainConfig().task_list() is None


def test_training_on_chosen_tasks_sees_only_their_instructions(fake_demos, tmp_path):
    trainer = Trainer(fake_demos, tmp_path / "one", TrainConfig(**{**CONFIG.__dict__, "tasks": "0"}))
    assert trainer.data.instructions == ["pick up the butter and place it in the basket"]


def test_bf16_autocast_trains_fp32_weights_close_to_fp32_and_may_change_on_resume(fake_demos, tmp_path):
    bf16 = TrainConfig(**{**CONFIG.__dict__, "precision": "bf16"})
    first = Trainer(fake_demos, tmp_path / "bf16", bf16)
    same_weights = Trainer(fake_demos, tmp_path / "fp32", CONFIG)
    with torch.no_grad():
        loss16, _ = first.loss_on(first.train_index[:4], augment=False)
        loss32, _ = same_weights.loss_on(first.train_index[:4], augment=False)
    assert loss16.dtype == torch.float32 and 0 < abs(float(loss16) - float(loss32)) < 0.05 * float(loss32)
    first.train(max_minutes=0.0)
    assert all(p.dtype == torch.float32 for p in first.model.parameters())
    resumed = Trainer(fake_demos, tmp_path / "bf16", CONFIG)  # a compute setting, like threads
    resumed.train()
    assert resumed.step == CONFIG.steps


def test_the_time_limit_counts_from_the_given_start(fake_demos, tmp_path):
    import time

    trainer = Trainer(fake_demos, tmp_path / "late", CONFIG)
    trainer.train(max_minutes=60.0, started=time.monotonic() - 3600)  # the hour went to loading the data
    assert trainer.step == CONFIG.log_every < CONFIG.steps  # so it stops at its first log step
    assert Trainer(fake_demos, tmp_path / "late", CONFIG).step == trainer.step  # and saved there


def test_init_starts_from_a_checkpoint_and_refuses_another_size(fake_demos, tmp_path):
    train(fake_demos, tmp_path / "first", CONFIG)
    start = load_checkpoint(tmp_path / "first" / CHECKPOINT_DIR, dtype=torch.float32).model.state_dict()
    tuned = Trainer(fake_demos, tmp_path / "tuned", TrainConfig(**{**CONFIG.__dict__, "init": str(tmp_path / "first" / CHECKPOINT_DIR)}))
    assert all(torch.equal(tuned.model.state_dict()[k], start[k]) for k in start)
    fresh = Trainer(fake_demos, tmp_path / "fresh", CONFIG)
    assert not all(torch.equal(fresh.model.state_dict()[k], start[k]) for k in start)
    with pytest.raises(ValueError, match="libero-small"):
        Trainer(fake_demos, tmp_path / "other", TrainConfig(**{**CONFIG.__dict__, "size": "libero-small", "init": str(tmp_path / "first" / CHECKPOINT_DIR)}))


def test_several_demo_folders_train_together(tmp_path):
    from .conftest import write_fake_demos

    a = write_fake_demos(tmp_path / "a", episodes_per_task=2)
    b = write_fake_demos(tmp_path / "b", episodes_per_task=1, steps=4, seed=1)
    info = train([a, b], tmp_path / "run", CONFIG)
    assert info["data"]["episodes"] == 6 and info["data"]["samples"] == 2 * 2 * 6 + 2 * 4
    assert info["data"]["folders"] == ["../a", "../b"]  # relative to the run's folder


def test_a_run_saved_before_a_setting_existed_still_resumes(fake_demos, tmp_path):
    train(fake_demos, tmp_path / "run", CONFIG)
    path = tmp_path / "run" / "train_state.pt"
    state = torch.load(path, weights_only=False)
    del state["config"]["init"]  # as written before --init was added
    torch.save(state, path)
    assert Trainer(fake_demos, tmp_path / "run", TrainConfig(**{**CONFIG.__dict__, "steps": 6})).step == 4


def test_photometric_augmentation_is_on_by_default_and_recorded(fake_demos, tmp_path):
    info = train(fake_demos, tmp_path / "run", CONFIG)
    assert {k: info["config"][k] for k in ("brightness", "contrast", "saturation", "hue")} == \
        {"brightness": 0.2, "contrast": 0.2, "saturation": 0.2, "hue": 0.05}
    trainer = Trainer(fake_demos, tmp_path / "other", CONFIG)
    frames = trainer.data.frames[:4]
    augmented, plain = trainer.pixels(frames, augment=True), trainer.pixels(frames, augment=False)
    unjittered = Trainer(fake_demos, tmp_path / "plain", TrainConfig(**{**CONFIG.__dict__, "brightness": 0.0, "contrast": 0.0,
                                                                         "saturation": 0.0, "hue": 0.0}))
    assert not torch.equal(augmented, plain)
    # The same random crops without the jitter (both generators start from the seed): the jitter is on.
    assert not torch.equal(augmented, unjittered.pixels(frames, augment=True))
    assert torch.equal(unjittered.pixels(frames, augment=False), plain)  # evaluation's view is never jittered


def test_a_run_from_before_the_jitter_resumes_only_without_it(fake_demos, tmp_path):
    train(fake_demos, tmp_path / "run", TrainConfig(**{**CONFIG.__dict__, "steps": 2}))
    state_path = tmp_path / "run" / "train_state.pt"
    state = torch.load(state_path, weights_only=False)
    for name in ("brightness", "contrast", "saturation", "hue"):
        del state["config"][name]  # what a run saved before these fields existed holds
    torch.save(state, state_path)
    with pytest.raises(ValueError, match="brightness: 0.0 -> 0.2"):
        Trainer(fake_demos, tmp_path / "run", CONFIG)
    off = TrainConfig(**{**CONFIG.__dict__, "brightness": 0.0, "contrast": 0.0, "saturation": 0.0, "hue": 0.0})
    assert Trainer(fake_demos, tmp_path / "run", off).step == 2


def test_trained_checkpoints_state_their_ttf_and_vla_cache_layers(fake_demos, tmp_path):
    from ttf_vla.models.openvla import inspect_checkpoint
    from ttf_vla.training.trainer import scaled_reuse_layers

    assert scaled_reuse_layers(32) == (2, 6, 9, 11) and scaled_reuse_layers(12) == (1, 2, 3, 4) and scaled_reuse_layers(3) == (1,)
    train(fake_demos, tmp_path / "run", CONFIG)
    config = inspect_checkpoint(tmp_path / "run" / CHECKPOINT_DIR)
    assert config.ttf_attention_layer == 16 and config.vla_cache_reuse_layers == (2, 6, 9, 11)


def test_task_weights_draw_a_task_more_often(fake_demos, tmp_path):
    trainer = Trainer(fake_demos, tmp_path / "weighted", TrainConfig(**{**CONFIG.__dict__, "task_weights": "1=4"}))
    tasks = trainer.data.task_index[torch.cat([trainer._sample(64) for _ in range(40)])]
    share = {int(t): float((tasks == t).double().mean()) for t in tasks.unique()}
    plain = Trainer(fake_demos, tmp_path / "plain", CONFIG)
    base = plain.data.task_index[plain.train_index]
    expected = 4 * float((base == 1).double().mean())
    expected /= expected + float((base != 1).double().mean())
    assert share[1] == pytest.approx(expected, abs=0.05) and share[1] > float((base == 1).double().mean()) + 0.1
    for bad in ("1", "1=0", "x=2", "-1=2", "1=inf"):
        with pytest.raises(ValueError, match="write task=weight"):
            TrainConfig(task_weights=bad)


def test_task_folders_are_parsed_checked_and_resume_on_the_same_episodes(fake_demos, tmp_path):
    assert TrainConfig(task_folders="3=demos-bbq+dagger4, 1=dagger3").folders() == {3: {"demos-bbq", "dagger4"}, 1: {"dagger3"}}
    assert TrainConfig().folders() == {}
    for bad in ("3", "x=demos", "-1=demos", "3=+"):
        with pytest.raises(ValueError, match="write task=folder"):
            TrainConfig(task_folders=bad)
    train(fake_demos, tmp_path / "run", CONFIG)
    # The same episodes named another way (every task from the one folder) resume: the data digest decides.
    same = TrainConfig(**{**CONFIG.__dict__, "task_folders": "1=demos", "steps": CONFIG.steps + 2})
    assert train(fake_demos, tmp_path / "run", same)["step"] == CONFIG.steps + 2


def test_a_finished_run_is_recognised_without_reading_its_frames(fake_demos, tmp_path, monkeypatch):
    first = train(fake_demos, tmp_path / "run", CONFIG)
    import ttf_vla.training.trainer as trainer_module

    def no_frames(*args, **kwargs):
        raise AssertionError("a finished run loaded its demonstrations again")

    monkeypatch.setattr(trainer_module, "load_demos", no_frames)
    assert train(fake_demos, tmp_path / "run", CONFIG) == first
    # More steps, another setting or other episodes are not finished: the trainer takes over (and loads).
    for other in (TrainConfig(**{**CONFIG.__dict__, "steps": CONFIG.steps + 1}), TrainConfig(**{**CONFIG.__dict__, "lr": 1e-3}),
                  TrainConfig(**{**CONFIG.__dict__, "tasks": "1"})):
        with pytest.raises(AssertionError, match="loaded its demonstrations"):
            train(fake_demos, tmp_path / "run", other)


def test_bf16_on_a_cpu_that_would_emulate_it_is_warned_about(monkeypatch):
    from ttf_vla.training.trainer import bf16_warning

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert "emulated" in bf16_warning("bf16") and "--precision fp32" in bf16_warning("bf16")
    assert bf16_warning("fp32") is None
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    assert bf16_warning("bf16") is None
