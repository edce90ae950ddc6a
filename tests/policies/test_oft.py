"""The OFT policy: two images, raw proprio and an instruction in, a chunk in dataset units out."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ttf_vla.models.oft import random_oft_checkpoint
from ttf_vla.models.oft.tiny import PROPRIO_Q01, PROPRIO_Q99
from ttf_vla.policies import OFTPolicy

torch.set_num_threads(1)

KEY = "libero_object_no_noops"


@pytest.fixture(scope="module")
def checkpoint():
    return random_oft_checkpoint("tiny", seed=0)


def frames(seed: int = 0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (224, 224, 3), dtype=np.uint8), rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)


def test_chunk_is_the_models_output_in_dataset_units(checkpoint) -> None:
    image, wrist = frames()
    proprio = (np.array(PROPRIO_Q01) + np.array(PROPRIO_Q99)) / 2  # normalises to ~0
    policy = OFTPolicy(checkpoint)
    chunk = policy.act_chunk(image, wrist, proprio, "pick up the milk", KEY)
    assert chunk.shape == (8, 7) and policy.chunk_size == 8

    processor, stats = checkpoint.processor, checkpoint.norm_stats[KEY]["action"]
    pixel_values = torch.cat([processor(image).pixel_values, processor(wrist).pixel_values], dim=1)
    ids = torch.tensor([checkpoint.tokenizer.prompt_ids("pick up the milk")])
    normalized = checkpoint.model.predict(pixel_values, ids, torch.zeros(1, 8)).numpy()[0]
    q01, q99 = np.array(stats["q01"]), np.array(stats["q99"])
    expected = np.concatenate([0.5 * (normalized[:, :6] + 1) * (q99[:6] - q01[:6] + 1e-8) + q01[:6], normalized[:, 6:]], axis=1)
    np.testing.assert_allclose(chunk, expected, atol=1e-5, rtol=0)

    record = policy.last.to_json()
    assert record["step"] == 0 and len(record["chunk"]) == 8 and record["flops"] > 0
    assert policy.last.flops_by_phase["head"] > 0
    policy.act_chunk(image, wrist, proprio, "pick up the milk", KEY)
    assert policy.last.step == 1
    policy.reset()
    assert policy.step == 0 and policy.last is None


def test_wrist_image_and_proprio_change_the_chunk(checkpoint) -> None:
    image, wrist = frames()
    policy = OFTPolicy(checkpoint)
    base = policy.act_chunk(image, wrist, PROPRIO_Q01, "pick up the milk", KEY)
    assert not np.allclose(base, policy.act_chunk(image, frames(1)[1], PROPRIO_Q01, "pick up the milk", KEY))
    assert not np.allclose(base, policy.act_chunk(image, wrist, PROPRIO_Q99, "pick up the milk", KEY))


def test_bad_input_is_named(checkpoint) -> None:
    image, wrist = frames()
    policy = OFTPolicy(checkpoint)
    with pytest.raises(ValueError, match=r"proprio must be 8 finite values .* got shape \(7,\)"):
        policy.act_chunk(image, wrist, np.zeros(7), "x", KEY)
    with pytest.raises(ValueError, match="proprio must be 8 finite values"):
        policy.act_chunk(image, wrist, np.full(8, np.nan), "x", KEY)
    with pytest.raises(ValueError, match="pass unnorm_key, one of: libero_10_no_noops"):
        policy.act_chunk(image, wrist, np.zeros(8), "x")
    with pytest.raises(ValueError, match="image array must be HxWx3"):
        policy.act_chunk(image, wrist[..., 0], np.zeros(8), "x", KEY)
    for label in ("ttf-kqv", "vla-cache"):
        with pytest.raises(ValueError, match=f"setting '{label}' does not run on OpenVLA-OFT: it reuses decoder K/V"):
            OFTPolicy(checkpoint, setting=label)
    with pytest.raises(ValueError, match="attention_layer=40 but this decoder has 32 layers"):
        OFTPolicy(checkpoint, setting="libero:attention_layer=40")


def test_ttf_keeps_each_cameras_own_tokens_and_switches_off_per_call(checkpoint) -> None:
    image, wrist = frames()
    policy, baseline = OFTPolicy(checkpoint, setting="libero"), OFTPolicy(checkpoint)
    first = policy.act_chunk(image, wrist, PROPRIO_Q01, "pick up the milk", KEY)
    np.testing.assert_array_equal(first, baseline.act_chunk(image, wrist, PROPRIO_Q01, "pick up the milk", KEY))
    assert policy.last.is_keyframe and policy.last.reused == {g: 0 for g in policy.last.reused}
    moved = frames(7)[1]  # the wrist moves with the hand, the third-person view stays
    policy.act_chunk(image, moved, PROPRIO_Q01, "pick up the milk", KEY)
    record = policy.last.to_json()
    assert not record["keyframe"] and set(record["reused"]) == {"primary.dino", "primary.siglip", "wrist.dino", "wrist.siglip"}
    assert record["reused"]["primary.dino"] == 256 - 70  # the still camera: all but the attention top-k
    assert record["reused"]["wrist.dino"] == 0  # every wrist patch changed
    with policy.ttf_disabled():
        plain = policy.act_chunk(image, moved, PROPRIO_Q01, "pick up the milk", KEY)
    np.testing.assert_array_equal(plain, baseline.act_chunk(image, moved, PROPRIO_Q01, "pick up the milk", KEY))
    assert policy.fusion.step == 2  # the switched-off call left the TTF state alone
    assert policy.stats.queries == 2 and policy.stats.reused_slots == 2 * (256 - 70)
    policy.reset()
    assert policy.fusion.step == 0 and policy.stats.queries == 0


def test_ttf_on_one_camera_recomputes_the_other_every_query(checkpoint) -> None:
    image, wrist = frames()
    policy = OFTPolicy(checkpoint, setting="libero:cameras=primary")
    policy.act_chunk(image, wrist, PROPRIO_Q01, "pick up the milk", KEY)
    policy.act_chunk(image, wrist, PROPRIO_Q01, "pick up the milk", KEY)  # nothing moved
    assert not policy.last.is_keyframe
    assert policy.last.reused["primary.dino"] == 256 - 70 and policy.last.reused["wrist.dino"] == 0
    with pytest.raises(ValueError, match="cameras hand, but this model sees primary, wrist"):
        OFTPolicy(checkpoint, setting="libero:cameras=hand")


def test_a_one_camera_model_refuses_a_camera_choice(tiny_checkpoint) -> None:
    from ttf_vla.policies import OpenVLAPolicy

    with pytest.raises(ValueError, match="fuses cameras wrist, but this model sees primary: cameras= chooses among several"):
        OpenVLAPolicy(tiny_checkpoint, setting="libero:cameras=wrist")


def test_a_batch_of_streams_gives_each_its_own_chunks(checkpoint) -> None:
    from ttf_vla.policies import act_chunk_batch

    settings = ("libero", "off", "libero:cameras=primary")
    texts = ("pick up the milk", "pick up the milk", "pick up the alphabet soup and place it in the basket")  # two lengths
    batched = [OFTPolicy(checkpoint, setting=s) for s in settings]
    alone = [OFTPolicy(checkpoint, setting=s) for s in settings]
    images = [frames(i) for i in range(3)]  # still cameras: the fused queries keep tokens
    for query in range(3):  # a keyframe, then two fused queries
        states = [np.array(PROPRIO_Q01) + 0.01 * (query + i) for i in range(3)]
        chunks = act_chunk_batch(batched, [im for im, _ in images], [w for _, w in images], states, list(texts), [KEY] * 3)
        for policy, own, (image, wrist), state, text, chunk in zip(batched, alone, images, states, texts, chunks):
            np.testing.assert_allclose(chunk, own.act_chunk(image, wrist, state, text, KEY), atol=1e-5, rtol=0)
            assert policy.last.batch == 3 and policy.last.reused == own.last.reused
    assert batched[0].stats.reused_slots == alone[0].stats.reused_slots > 0
    image, wrist = frames()
    with pytest.raises(ValueError, match="appears twice"):
        act_chunk_batch([batched[0], batched[0]], [image] * 2, [wrist] * 2, [PROPRIO_Q01] * 2, ["x"] * 2, [KEY] * 2)
    step = batched[0].fusion.step
    with pytest.raises(ValueError, match="proprio must be 8 finite values"):  # refused before any state changes
        act_chunk_batch(batched[:2], [image] * 2, [wrist] * 2, [PROPRIO_Q01, np.zeros(7)], ["x"] * 2, [KEY] * 2)
    assert batched[0].fusion.step == step
