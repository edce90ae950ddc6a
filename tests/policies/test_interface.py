"""The one policy interface (`policies.base`) and the registry: every family answers `infer` with a chunk, says
what it reads, and batches through `infer_batch`; the registry tells a directory's family."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ttf_vla.cli import build_parser
from ttf_vla.models.oft import make_oft_checkpoint, random_oft_checkpoint
from ttf_vla.models.oft.tiny import PROPRIO_Q01, PROPRIO_Q99
from ttf_vla.models.openvla import CheckpointError
from ttf_vla.policies import (FAMILIES, Observation, OFTPolicy, OpenVLAPolicy, check_setting, family_for, family_named,
                              family_of, infer_batch, inspect_any_checkpoint, load_any_checkpoint, policy_for)

KEY = "libero_object_no_noops"
TEXT = "pick up the milk and place it in the basket"


@pytest.fixture(scope="module")
def oft():
    return random_oft_checkpoint("tiny", seed=0)


def images(seed: int, cameras=("primary", "wrist")) -> dict:
    rng = np.random.default_rng(seed)
    return {camera: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for camera in cameras}


PROPRIO = (np.array(PROPRIO_Q01) + np.array(PROPRIO_Q99)) / 2


def test_each_family_declares_what_it_reads_and_answers(tiny_checkpoint, oft):
    openvla, chunked = policy_for(tiny_checkpoint), policy_for(oft, setting="libero")
    assert isinstance(openvla, OpenVLAPolicy) and isinstance(chunked, OFTPolicy)
    assert (openvla.cameras, openvla.proprio_dim, openvla.chunk_size, openvla.execute) == (("primary",), 0, 1, 1)
    assert (chunked.cameras, chunked.proprio_dim, chunked.chunk_size, chunked.execute) == (("primary", "wrist"), 8, 8, 8)
    assert (openvla.action_dim, chunked.action_dim) == (7, 7)  # what a server tells its clients (openpi's metadata)
    assert openvla.slots_per_query == 2 * 256 and chunked.slots_per_query == 2 * 2 * 256  # two towers (and cameras)
    assert openvla.batchable and chunked.batchable and not policy_for(tiny_checkpoint, setting="ttf-kqv").batchable


def test_infer_is_the_familys_own_call_as_a_chunk(tiny_checkpoint, oft):
    seen = images(0)
    openvla, alone = policy_for(tiny_checkpoint, setting="libero"), policy_for(tiny_checkpoint, setting="libero")
    for t in range(3):
        frame = images(t)["primary"]
        chunk = openvla.infer(Observation({"primary": frame}, TEXT, unnorm_key=KEY))
        assert chunk.shape == (1, 7)
        np.testing.assert_array_equal(chunk[0], alone.act(frame, TEXT, KEY))
        np.testing.assert_array_equal(openvla.last.actions, chunk)
    chunked, direct = policy_for(oft, setting="libero"), policy_for(oft, setting="libero")
    chunk = chunked.infer(Observation(seen, TEXT, PROPRIO, KEY))
    assert chunk.shape == (8, 7)
    np.testing.assert_array_equal(chunk, direct.act_chunk(seen["primary"], seen["wrist"], PROPRIO, TEXT, KEY))
    np.testing.assert_array_equal(chunked.last.actions, chunk)


def test_an_observation_without_what_the_policy_reads_is_refused_by_name(oft):
    policy = policy_for(oft)
    with pytest.raises(ValueError, match="reads the cameras primary, wrist; the observation has no wrist image"):
        policy.infer(Observation(images(0, ("primary",)), TEXT, PROPRIO, KEY))
    with pytest.raises(ValueError, match="reads a 8-d proprio; the observation has none"):
        policy.infer(Observation(images(0), TEXT, None, KEY))
    assert policy.step == 0  # refused before the model: no episode state moved


def test_infer_batch_answers_each_stream_as_alone_and_refuses_mixed_families(tiny_checkpoint, oft):
    streams = [policy_for(tiny_checkpoint, setting="libero") for _ in range(2)]
    alone = [policy_for(tiny_checkpoint, setting="libero") for _ in range(2)]
    for t in range(2):
        frames = [images(10 * t + i)["primary"] for i in range(2)]
        batched = infer_batch(streams, [Observation({"primary": f}, TEXT, unnorm_key=KEY) for f in frames])
        for policy, frame, answer in zip(alone, frames, batched):
            assert answer.shape == (1, 7)
            assert policy.infer(Observation({"primary": frame}, TEXT, unnorm_key=KEY)).tolist() == answer.tolist()
    chunked = [policy_for(oft) for _ in range(2)]
    answers = infer_batch(chunked, [Observation(images(i), TEXT, PROPRIO, KEY) for i in range(2)])
    for i, answer in enumerate(answers):
        torch.testing.assert_close(torch.from_numpy(answer), torch.from_numpy(
            policy_for(oft).infer(Observation(images(i), TEXT, PROPRIO, KEY))), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="of one family"):
        infer_batch([streams[0], chunked[0]], [Observation(images(0, ("primary",)), TEXT, unnorm_key=KEY),
                                               Observation(images(0), TEXT, PROPRIO, KEY)])
    with pytest.raises(ValueError, match="one observation per policy"):
        infer_batch(streams, [Observation(images(0, ("primary",)), TEXT, unnorm_key=KEY)])


def test_the_registry_tells_a_directory_family_and_loads_it(tmp_path, tiny_checkpoint_dir):
    oft_dir = make_oft_checkpoint(tmp_path / "oft")
    assert family_of(oft_dir).name == "oft" and family_of(tiny_checkpoint_dir).name == "openvla"
    assert family_for(inspect_any_checkpoint(oft_dir)) is family_of(oft_dir)
    loaded = load_any_checkpoint(oft_dir, dtype=torch.float32)
    assert family_for(loaded).name == "oft" and isinstance(policy_for(loaded), OFTPolicy)
    assert family_of(oft_dir).inputs(inspect_any_checkpoint(oft_dir)) == (("primary", "wrist"), 8)
    with pytest.raises(ValueError, match="does not run on OpenVLA-OFT"):  # what a setting means is the family's
        check_setting("ttf-kqv", inspect_any_checkpoint(oft_dir))
    assert check_setting("ttf-kqv", inspect_any_checkpoint(tiny_checkpoint_dir)).kind == "ttf-kqv"
    with pytest.raises(CheckpointError):  # a folder that is no checkpoint: the OpenVLA loader names what is missing
        load_any_checkpoint(tmp_path / "empty")
    with pytest.raises(ValueError, match="no model family named 'pi9'; the families: oft, pi0, pi05, openvla"):
        family_named("pi9")
    with pytest.raises(TypeError, match="no checkpoint or config of a known family"):
        family_for(object())


def test_the_command_line_offers_every_family():
    choices = next(a for a in build_parser()._subparsers._group_actions[0].choices["make-tiny-checkpoint"]._actions
                   if a.dest == "arch").choices
    assert sorted(choices) == sorted(f.name for f in FAMILIES)
