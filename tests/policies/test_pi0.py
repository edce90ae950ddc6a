"""pi0 as a policy (`policies.pi0`): what it declares, its inputs as pi0 prepares them, reproducible noise, the
record, TTF per camera and its switch-off, the settings it runs, batching, and the registry's entry."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ttf_vla.models.pi0 import make_pi0_checkpoint, random_pi0_checkpoint
from ttf_vla.policies import (Observation, Pi0Policy, check_setting, family_of, infer_batch, inspect_any_checkpoint,
                              load_any_checkpoint, pi0_setting, policy_for)
from ttf_vla.policies.pi0 import resize_with_pad

TEXT = "put the bowl on the plate"
PRIMARY, WRIST = "observation.images.image", "observation.images.image2"


@pytest.fixture(scope="module")
def pi0():
    return random_pi0_checkpoint("tiny", seed=1)


def observation(pi0, seed=0, size=256, **changes):
    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("primary", "wrist")}
    proprio = pi0.stats["observation.state"]["mean"] + rng.normal(size=8) * 0.01
    return Observation(**{"images": images, "instruction": TEXT, "proprio": proprio, **changes})


def test_it_declares_what_it_reads(pi0):
    off, ttf = Pi0Policy(pi0), Pi0Policy(pi0, setting="libero")
    assert (off.cameras, off.proprio_dim, off.chunk_size, off.execute, off.slots_per_query) == (("primary", "wrist"), 8, 50, 5, 512)
    assert off.batchable and ttf.batchable


def test_infer_is_the_models_step_on_pi0s_inputs_in_dataset_units(pi0):
    policy = Pi0Policy(pi0)
    seen = observation(pi0)
    chunk = policy.infer(seen)
    assert chunk.shape == (50, 7) and chunk.dtype == np.float64
    # By hand: resize to 224, [-1, 1], the state normalised and padded, the first noise of a generator seeded 0.
    images = {key: F.interpolate(torch.from_numpy(seen.images[c]).permute(2, 0, 1)[None].float() / 255, size=(224, 224),
                                 mode="bilinear", align_corners=False).clamp(0, 1) * 2 - 1
              for c, key in (("primary", PRIMARY), ("wrist", WRIST))}
    s = pi0.stats["observation.state"]
    state = torch.zeros(1, 32)
    state[0, :8] = torch.from_numpy((seen.proprio - s["mean"]) / (s["std"] + 1e-8))
    tokens, mask = pi0.tokenizer.encode(TEXT)
    noise = torch.randn(1, 50, 32, generator=torch.Generator().manual_seed(0))
    actions = pi0.model.step(images, None, tokens, mask, state, noise).actions[0, :, :7].double().numpy()
    a = pi0.stats["action"]
    np.testing.assert_allclose(chunk, actions * a["std"] + a["mean"], rtol=0, atol=1e-12)
    assert policy.last.step == 0 and policy.last.batch == 1 and policy.last.flops > 0 and policy.last.ms > 0
    np.testing.assert_array_equal(policy.last.actions, chunk)
    assert policy.last.reused == {"primary.siglip": 0, "wrist.siglip": 0} and not policy.last.is_keyframe


def test_the_noise_is_the_policys_own_and_reset_replays_it(pi0):
    a, b = Pi0Policy(pi0), Pi0Policy(pi0)
    first = a.infer(observation(pi0))
    np.testing.assert_array_equal(first, b.infer(observation(pi0)))
    second = a.infer(observation(pi0))
    assert not np.array_equal(first, second)  # the next query draws new noise
    a.reset()
    np.testing.assert_array_equal(a.infer(observation(pi0)), first)
    assert not np.array_equal(Pi0Policy(pi0, seed=1).infer(observation(pi0)), first)


def test_resize_with_pad_keeps_the_aspect_on_black_and_leaves_224_alone():
    square = torch.rand(1, 3, 224, 224)
    assert resize_with_pad(square, 224) is square
    wide = torch.rand(1, 3, 112, 224)
    out = resize_with_pad(wide, 224)
    assert out.shape == (1, 3, 224, 224)
    assert torch.equal(out[:, :, 56:168], wide) and not out[:, :, :56].any() and not out[:, :, 168:].any()


def test_ttf_records_per_camera_and_ttf_disabled_runs_the_plain_model(pi0):
    ttf, off = Pi0Policy(pi0, setting="libero:mode=pixel"), Pi0Policy(pi0)
    seen = observation(pi0)
    ttf.infer(seen)
    assert ttf.last.is_keyframe and ttf.last.reused == {"primary.siglip": 0, "wrist.siglip": 0}
    off.infer(seen)
    with ttf.ttf_disabled():
        plain = ttf.infer(seen)
    np.testing.assert_array_equal(plain, off.infer(seen))  # same noise draw, no fusion
    assert ttf.fusion.step == 1  # untouched by the plain call
    ttf.infer(seen)  # the same frame again: the pixel detector reuses every token
    assert not ttf.last.is_keyframe and ttf.last.reused == {"primary.siglip": 256, "wrist.siglip": 256}
    assert ttf.stats.queries == 2 and ttf.stats.reused_slots == 512
    per_camera = ttf.stats_per_camera  # by the policy's camera names, as evaluation records them
    assert set(per_camera) == {"primary", "wrist"} and per_camera["wrist"].reused_slots == 256
    assert set(off.stats_per_camera) == {"primary", "wrist"} and off.stats_per_camera["primary"].reused_slots == 0


def test_a_ttf_subset_of_cameras_leaves_the_other_fresh(pi0):
    policy = Pi0Policy(pi0, setting="libero:mode=pixel,cameras=wrist")
    for _ in range(2):
        policy.infer(observation(pi0))
    assert policy.last.reused == {"primary.siglip": 0, "wrist.siglip": 256}


def test_the_settings_pi0_runs(pi0):
    config = pi0.model.config
    assert pi0_setting("off", config).ttf is None
    assert pi0_setting("libero", config).ttf.attention_layer == 2  # mid-depth of the tiny model's 4 layers
    assert pi0_setting("libero:layer=1", config).ttf.attention_layer == 1
    kqv = pi0_setting("ttf-kqv", config)
    assert kqv.kind == "ttf-kqv" and kqv.ttf.attention_layer == 2 and kqv.ttf.keyframe == 3
    for label in ("vla-cache", "vla-cache+ttf"):
        with pytest.raises(ValueError, match=f"setting {re.escape(repr(label))} does not run on pi0: VLA-Cache"):
            pi0_setting(label, config)
    with pytest.raises(ValueError, match="towers=1 reuses K/V inside OpenVLA's vision towers, and pi0's SigLIP runs in full"):
        pi0_setting("ttf-kqv:towers=1", config)
    with pytest.raises(ValueError, match="attention_source must be 'text'"):
        pi0_setting("libero:attention=action", config)
    with pytest.raises(ValueError, match="attention_layer=4 but pi0's decoders have 4 layers"):
        pi0_setting("libero:layer=4", config)
    with pytest.raises(ValueError, match="fuses cameras side; pi0's policy sees primary, wrist"):
        pi0_setting("libero:cameras=side", config)


def test_a_batch_of_streams_answers_each_as_alone_each_with_its_own_ttf_state(pi0):
    """A TTF stream, a TTF-off stream and another TTF stream in one forward, over four queries (a keyframe, two fused
    ones, a keyframe): each chunk and record as the stream's own `infer`."""
    settings = ["libero", "off", "libero:mode=pixel"]
    streams = [Pi0Policy(pi0, setting=s, seed=i) for i, s in enumerate(settings)]
    alone = [Pi0Policy(pi0, setting=s, seed=i) for i, s in enumerate(settings)]
    base = [observation(pi0, seed=i) for i in range(3)]
    for t in range(4):
        seen = []
        for o in base:  # the top patch row changes a little each query; the rest stays
            images = {c: x.copy() for c, x in o.images.items()}
            for x in images.values():
                x[:14] = np.clip(x[:14].astype(int) + 9 * t, 0, 255).astype(np.uint8)
            seen.append(Observation(images, TEXT, o.proprio))
        answers = infer_batch(streams, seen)
        for policy, batched, answer, o in zip(alone, streams, answers, seen):
            np.testing.assert_allclose(answer, policy.infer(o), atol=1e-5, rtol=0)
            assert batched.last.batch == 3
            assert (batched.last.is_keyframe, batched.last.reused) == (policy.last.is_keyframe, policy.last.reused)
    assert streams[0].stats.reused_slots > 0 and streams[2].stats.reused_slots > 0


def test_bad_observations_are_refused_before_the_model(pi0):
    policy = Pi0Policy(pi0)
    with pytest.raises(ValueError, match="one set of statistics"):
        policy.infer(observation(pi0, unnorm_key="libero_spatial_no_noops"))
    with pytest.raises(ValueError, match="proprio must be 8 finite values"):
        policy.infer(observation(pi0, proprio=np.zeros(7)))
    with pytest.raises(ValueError, match="the observation has no wrist image"):
        policy.infer(Observation({"primary": observation(pi0).images["primary"]}, TEXT, np.zeros(8)))
    assert policy.step == 0


def test_the_registry_knows_pi0(tmp_path):
    path = make_pi0_checkpoint(tmp_path / "pi0")
    family = family_of(path)
    assert family.name == "pi0" and family.inputs(inspect_any_checkpoint(path)) == (("primary", "wrist"), 8)
    policy = policy_for(load_any_checkpoint(path, dtype=torch.float32), setting="libero")
    assert isinstance(policy, Pi0Policy) and policy.fusion is not None
    assert check_setting("ttf-kqv", inspect_any_checkpoint(path)).kind == "ttf-kqv"
    with pytest.raises(ValueError, match="does not run on pi0"):
        check_setting("vla-cache", inspect_any_checkpoint(path))


def moving(pi0, t, seed=0):
    """An observation whose top patch rows brighten with t, the rest still: some patches fused, some not."""
    o = observation(pi0, seed=seed)
    images = {c: x.copy() for c, x in o.images.items()}
    for x in images.values():
        x[:32] = np.clip(x[:32].astype(int) + 40 * t, 0, 255).astype(np.uint8)
    return Observation(images, TEXT, o.proprio)


def test_ttf_kqv_runs_alone_records_its_reuse_and_resets_with_the_episode(pi0):
    kqv, off = Pi0Policy(pi0, setting="ttf-kqv:mode=pixel"), Pi0Policy(pi0)
    assert not kqv.batchable and kqv.reuse is not None
    first = kqv.infer(moving(pi0, 0))
    np.testing.assert_array_equal(first, off.infer(moving(pi0, 0)))  # a keyframe is the baseline, bit for bit
    assert kqv.last.is_keyframe and kqv.last.kv_reused == [] and kqv.last.prefill_rows == 3 * 256 + 48
    kqv.infer(moving(pi0, 1))
    off.infer(moving(pi0, 1))  # the same noise draws from here on
    n = 256
    fused = {camera: sorted(set(range(n)) - set(kqv.last.recompute[f"{camera}.siglip"])) for camera in ("primary", "wrist")}
    assert fused["primary"] and fused["wrist"]  # the still rows fuse, the brightened ones do not
    assert kqv.last.kv_reused == fused["primary"] + [n + i for i in fused["wrist"]]  # slot 0 primary, slot 1 wrist
    assert kqv.last.prefill_rows == 3 * n + 48 - len(kqv.last.kv_reused)
    with pytest.raises(ValueError, match="ttf-kqv.* keeps a prefix cache per stream and does not batch"):
        infer_batch([kqv, Pi0Policy(pi0)], [moving(pi0, 2)] * 2)
    with kqv.ttf_disabled():  # the plain model, batchable, its reuse state untouched
        assert kqv.batchable
        cache = kqv.reuse.cache
        np.testing.assert_array_equal(kqv.infer(moving(pi0, 2)), off.infer(moving(pi0, 2)))
        assert kqv.reuse.cache is cache and kqv.last.kv_reused == []
    kqv.reset()
    assert kqv.reuse.cache is None and kqv.fusion.step == 0
    np.testing.assert_array_equal(kqv.infer(moving(pi0, 0)), first)  # a new episode: a keyframe, the same noise
