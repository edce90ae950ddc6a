"""ttf-kqv on pi0 (`models.pi0.kv_reuse`): the fused patches' prefix rows keep the cache's K/V, every other row runs;
exact where nothing moved, an approximation (measured here, nonzero) where something did."""

from __future__ import annotations

import copy

import pytest
import torch

from ttf_vla.fusion import CameraFusion, preset
from ttf_vla.measure import flops
from ttf_vla.models.pi0 import Pi0KVReuse

from .conftest import PRIMARY, WRIST, query
from .test_flops import gemma_flops

LIBERO = preset("libero").replace(attention_layer=2)  # tiny pi0 has 4 layers
N = 256


def frames(q, t):
    """Frame t: the top two patch rows of each camera brighten with t, the rest stays (pixel TTF fuses the rest)."""
    images = {c: x.clone() for c, x in q[0].items()}
    for x in images.values():
        x[:, :, :28] = (x[:, :, :28] + 0.3 * t).clamp(-1, 1)
    return images


def step(pi0, images, q, fusion=None, reuse=None, tokens=None, mask=None):
    _, t, m, state, noise = q
    return pi0.model.step(images, None, t if tokens is None else tokens, m if mask is None else mask, state, noise,
                          fusion, reuse=reuse)


def paired(pi0, q, t, fusion, reuse):
    """The reuse step and, from a copy of the same TTF state (the same fused tokens), the plain TTF step."""
    twin = copy.deepcopy(fusion)
    reused = step(pi0, frames(q, t), q, fusion, reuse)
    return reused, step(pi0, frames(q, t), q, twin)


def test_a_keyframe_under_ttf_kqv_is_the_ttf_off_step_bit_for_bit(pi0):
    q = query(pi0, seed=0)
    fusion, reuse = CameraFusion(LIBERO, [PRIMARY, WRIST]), Pi0KVReuse()
    for t in range(4):  # keyframes at 0 and 3
        out = step(pi0, frames(q, t), q, fusion, reuse)
        keyframe = all(s.is_keyframe for s in out.fusion.values())
        assert keyframe == (t % 3 == 0) and (reuse.skipped is None) == keyframe
        if keyframe:
            assert torch.equal(out.actions, step(pi0, frames(q, t), q).actions)
            assert reuse.rows == 3 * N + 48  # a keyframe starts the cache over: every row ran


def test_with_nothing_fused_the_reuse_step_is_the_plain_ttf_step(pi0):
    q = query(pi0, seed=1)
    fusion, reuse = CameraFusion(LIBERO.replace(mode="pixel"), [PRIMARY, WRIST]), Pi0KVReuse()
    step(pi0, q[0], q, fusion, reuse)
    other = query(pi0, seed=2)[0]  # another random frame: every patch changes, nothing fuses
    twin = copy.deepcopy(fusion)
    out = step(pi0, other, q, fusion, reuse)
    assert not any(bool(s.is_keyframe) for s in out.fusion.values())
    assert all(int(s.reused["siglip"]) == 0 for s in out.fusion.values())
    assert reuse.skipped is None and reuse.rows == 3 * N + 48
    assert torch.equal(out.actions, step(pi0, other, q, twin).actions)


def test_the_rows_skipped_are_exactly_the_fused_patches_slots(pi0):
    q = query(pi0, seed=3)
    fusion, reuse = CameraFusion(LIBERO, [PRIMARY, WRIST]), Pi0KVReuse()
    step(pi0, frames(q, 0), q, fusion, reuse)
    before = copy.deepcopy(reuse.cache)
    out = step(pi0, frames(q, 1), q, fusion, reuse)
    skipped = torch.zeros(3 * N + 48, dtype=torch.bool)
    skipped[reuse.skipped] = True
    for old, new in zip(before.k + before.v, reuse.cache.k + reuse.cache.v):
        assert torch.equal(old[:, :, skipped], new[:, :, skipped])  # the skipped slots keep the last query's K/V
    changed = torch.tensor([c for c in range(2 * N) if not skipped[c] and c % N < 32])  # the brightened rows' patches
    assert changed.numel() and not torch.isclose(before.k[0][:, :, changed], reuse.cache.k[0][:, :, changed]).all()
    slots = pi0.model.cameras
    expected = torch.cat([slots.index(c) * N + torch.nonzero(~s.recompute["siglip"][0]).flatten()
                          for c, s in out.fusion.items()]).sort().values
    assert 0 < expected.numel() < 2 * N  # some fused, some recomputed in each camera's grid
    assert torch.equal(reuse.skipped, expected)
    assert int(expected.max()) < 2 * N  # never the empty camera's slot, never the prompt
    assert reuse.rows == 3 * N + 48 - expected.numel()


def test_the_prefix_flops_drop_by_the_skipped_rows_share(pi0):
    c = pi0.model.config
    q = query(pi0, seed=4)
    fusion, reuse = CameraFusion(LIBERO, [PRIMARY, WRIST]), Pi0KVReuse()
    step(pi0, frames(q, 0), q, fusion, reuse)
    twin = copy.deepcopy(fusion)
    meters = flops.Meter(), flops.Meter()
    with flops.metering(meters[0]):
        step(pi0, frames(q, 1), q, fusion, reuse)
    with flops.metering(meters[1]):
        step(pi0, frames(q, 1), q, twin)
    reused, plain = (m.flops for m in meters)
    prefix, kept = c.prefix_length, c.prefix_length - reuse.skipped.numel()
    # Every prefill term is linear in the rows that run (projections, MLP) or rows x all keys (attention).
    assert reused["prefill"] * prefix == plain["prefill"] * kept
    g = c.paligemma  # by hand: every layer on the kept rows against all keys, the last one K/V only
    last = 2 * kept * 2 * g.width * g.num_heads * g.head_dim + 2 * kept * 3 * g.width * g.mlp_dim
    assert reused["prefill"] == gemma_flops(g, kept, prefix) - last - 4 * g.num_heads * kept * prefix * g.head_dim
    image_rows = 2 * N - reuse.skipped.numel()  # the projector runs on the two cameras' recomputed patches only
    assert reused["projector"] == 2 * image_rows * c.vision.width * g.width
    for phase in ("vision", "suffix", "probe"):  # SigLIP in full, the suffix reads the whole cache, one capture
        assert reused[phase] == plain[phase]


def test_a_query_that_is_not_a_keyframe_without_a_cache_raises(pi0):
    q = query(pi0, seed=5)
    fusion = CameraFusion(LIBERO, [PRIMARY, WRIST])
    step(pi0, frames(q, 0), q, fusion)  # the TTF state advanced without the reuse state
    with pytest.raises(RuntimeError, match="not a keyframe, but no prefix cache"):
        step(pi0, frames(q, 1), q, fusion, Pi0KVReuse())
    with pytest.raises(ValueError, match="needs one stream's TTF state"):
        step(pi0, frames(q, 1), q, None, Pi0KVReuse())


def test_exact_cached_kv_give_the_plain_chunk_and_the_cache_is_read(pi0):
    """The same frame again: pixel TTF fuses every patch, whose cached K/V are then the true ones, so skipping their
    rows changes nothing but rounding; corrupting one skipped slot's cached K/V moves the chunk."""
    q = query(pi0, seed=6)
    fusion, reuse = CameraFusion(LIBERO.replace(mode="pixel"), [PRIMARY, WRIST]), Pi0KVReuse()
    step(pi0, q[0], q, fusion, reuse)
    saved = copy.deepcopy((fusion, reuse))
    reused, plain = paired(pi0, q, 0, fusion, reuse)
    assert reuse.skipped.numel() == 2 * N
    torch.testing.assert_close(reused.actions, plain.actions, atol=1e-5, rtol=0)
    fusion, reuse = saved
    for k in reuse.cache.k:
        k[:, :, 5] += 1.0  # patch 5 of the primary camera, skipped
    corrupted = step(pi0, frames(q, 0), q, fusion, reuse)
    assert (corrupted.actions - plain.actions).abs().max() > 1e-3


def test_on_moving_frames_the_chunk_departs_from_plain_ttf(pi0):
    """The approximation is not free: with the same fused tokens, skipping their rows moves the chunk (bidirectional
    prefix: the skipped rows' true K/V depend on the recomputed patches)."""
    q = query(pi0, seed=7)
    fusion, reuse = CameraFusion(LIBERO, [PRIMARY, WRIST]), Pi0KVReuse()
    step(pi0, frames(q, 0), q, fusion, reuse)
    gaps = []
    for t in (1, 2):
        reused, plain = paired(pi0, q, t, fusion, reuse)
        assert reuse.skipped.numel() > 0
        gaps.append(float((reused.actions - plain.actions)[0, :, :7].abs().mean()))
    assert min(gaps) > 1e-4, gaps


def test_a_new_prompt_length_starts_the_cache_over(pi0):
    q = query(pi0, seed=8)
    fusion, reuse = CameraFusion(LIBERO, [PRIMARY, WRIST]), Pi0KVReuse()
    step(pi0, frames(q, 0), q, fusion, reuse)
    tokens, mask = pi0.tokenizer.encode("pick up the ketchup")
    assert int(mask.sum()) != int(q[2].sum())
    out = step(pi0, frames(q, 1), q, fusion, reuse, tokens, mask)
    assert not all(s.is_keyframe for s in out.fusion.values())
    assert reuse.skipped is None and reuse.rows == 3 * N + 48  # every row ran, into a fresh cache
    step(pi0, frames(q, 2), q, fusion, reuse, tokens, mask)
    assert reuse.skipped.numel() > 0  # the same prompt again: reuse resumes


def test_one_stream_only(pi0):
    q = query(pi0, seed=9, batch=2)
    with pytest.raises(ValueError, match="runs one episode stream"):
        step(pi0, q[0], q, CameraFusion(LIBERO, [PRIMARY, WRIST]), Pi0KVReuse())
