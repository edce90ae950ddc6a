"""OFT checkpoint directories: the reference's layout round trip, and a clear refusal for each way one can be wrong."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from ttf_vla.models.openvla import CheckpointError, inspect_checkpoint, load_checkpoint
from ttf_vla.models.oft import (inspect_oft_checkpoint, is_oft_checkpoint, load_oft_checkpoint, make_oft_checkpoint,
                                random_oft_checkpoint)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    return make_oft_checkpoint(tmp_path_factory.mktemp("oft") / "tiny")


@pytest.fixture
def copy(stored, tmp_path):
    target = tmp_path / "ckpt"
    shutil.copytree(stored, target)
    return target


def test_layout_is_the_references(stored) -> None:
    names = {p.name for p in stored.iterdir()}
    assert {"config.json", "dataset_statistics.json", "model.safetensors.index.json",
            "action_head--0_checkpoint.pt", "proprio_projector--0_checkpoint.pt"} <= names
    head = torch.load(stored / "action_head--0_checkpoint.pt", weights_only=True)
    assert all(k.startswith("module.") for k in head) and "module.model.fc1.weight" in head
    assert "use_proprio" not in json.loads((stored / "config.json").read_text())  # no OFT flags, as the real ones
    assert is_oft_checkpoint(stored)


@torch.no_grad()
def test_round_trip_gives_the_same_chunk(stored, inputs) -> None:
    loaded = load_oft_checkpoint(stored, dtype=torch.float32)
    assert inspect_oft_checkpoint(stored).proprio_dim == 8
    torch.testing.assert_close(loaded.model.predict(*inputs), random_oft_checkpoint().model.predict(*inputs), atol=0, rtol=0)
    assert "proprio" in loaded.norm_stats["libero_object_no_noops"]


@torch.no_grad()
def test_state_dicts_without_the_ddp_prefix_load_too(copy, stored, inputs) -> None:
    for name in ("proprio_projector--0_checkpoint.pt", "action_head--0_checkpoint.pt"):
        file = copy / name
        torch.save({k.removeprefix("module."): v for k, v in torch.load(file, weights_only=True).items()}, file)
        assert not any(k.startswith("module.") for k in torch.load(file, weights_only=True))
    stripped, prefixed = load_oft_checkpoint(copy, dtype=torch.float32), load_oft_checkpoint(stored, dtype=torch.float32)
    torch.testing.assert_close(stripped.model.predict(*inputs), prefixed.model.predict(*inputs), atol=0, rtol=0)


def test_the_openvla_loader_refuses_an_oft_directory(stored) -> None:
    for read in (load_checkpoint, inspect_checkpoint):
        with pytest.raises(CheckpointError, match=r"is an OpenVLA-OFT checkpoint \(it has action_head--\*_checkpoint.pt\): load it with ttf_vla.models.oft.load_oft_checkpoint"):
            read(stored)


def rewrite(file, change) -> None:
    state = torch.load(file, weights_only=True)
    change(state)
    torch.save(state, file)


@pytest.mark.parametrize("break_it, message", [
    (lambda d: (d / "action_head--0_checkpoint.pt").unlink(),
     r"needs exactly one action_head--\{step\}_checkpoint.pt, found none"),
    (lambda d: shutil.copy(d / "proprio_projector--0_checkpoint.pt", d / "proprio_projector--150000_checkpoint.pt"),
     "found proprio_projector--0_checkpoint.pt, proprio_projector--150000_checkpoint.pt"),
    (lambda d: rewrite(d / "action_head--0_checkpoint.pt", lambda s: s.pop("module.model.fc2.bias")),
     "does not match OFT's action_head: missing model.fc2.bias"),
    (lambda d: rewrite(d / "action_head--0_checkpoint.pt", lambda s: s.update({"module.model.extra": torch.zeros(1)})),
     "unexpected model.extra"),
    (lambda d: rewrite(d / "proprio_projector--0_checkpoint.pt", lambda s: s.update({"module.fc1.weight": torch.zeros(64, 7)})),
     r"tensor fc1.weight has shape \(64, 7\) in proprio_projector--0_checkpoint.pt, OFT's proprio_projector expects \(64, 8\)"),
    (lambda d: torch.save(torch.nn.Linear(2, 2), d / "action_head--0_checkpoint.pt"),
     "cannot read .*action_head--0_checkpoint.pt as a state dict of tensors"),
    (lambda d: (d / "proprio_projector--0_checkpoint.pt").write_bytes(b"not a zip"),
     "cannot read .*proprio_projector--0_checkpoint.pt"),
])
def test_broken_directories_are_refused_by_name(copy, break_it, message) -> None:
    break_it(copy)
    for read in (inspect_oft_checkpoint, lambda p: load_oft_checkpoint(p, dtype=torch.float32)):
        with pytest.raises(CheckpointError, match=message):
            read(copy)


def test_statistics_without_proprio_are_refused(copy) -> None:
    stats = json.loads((copy / "dataset_statistics.json").read_text())
    del stats["libero_goal_no_noops"]["proprio"]
    (copy / "dataset_statistics.json").write_text(json.dumps(stats))
    with pytest.raises(CheckpointError, match="statistics of 'libero_goal_no_noops' have no proprio q01/q99"):
        inspect_oft_checkpoint(copy)
    stats["libero_goal_no_noops"]["proprio"] = {"q01": [0.0] * 7, "q99": [1.0] * 7}
    (copy / "dataset_statistics.json").write_text(json.dumps(stats))
    with pytest.raises(CheckpointError, match=r"have \[7\] values, the model takes 8"):
        load_oft_checkpoint(copy, dtype=torch.float32)


def test_a_broken_vla_part_is_refused_as_for_openvla(copy) -> None:
    (copy / "tokenizer.json").unlink()
    with pytest.raises(CheckpointError, match="is missing tokenizer.json"):
        inspect_oft_checkpoint(copy)
