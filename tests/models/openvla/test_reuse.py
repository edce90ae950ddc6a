"""VLA-Cache, TTF on VLA-Cache and ttf-kqv inside our OpenVLA: exactness where nothing is reusable,
true positions where rows are dropped, measured FLOPs, and per-episode state."""

import numpy as np
import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from ttf_vla.quickstart import DEMO_INSTRUCTION as INSTRUCTION
from ttf_vla.quickstart import DEMO_UNNORM_KEY as KEY
from ttf_vla.fusion import DetectorMasks, TemporalFusion, preset
from ttf_vla.models.openvla.llama import KVCache, LlamaConfig, LlamaForCausalLM
from ttf_vla.models.openvla.reuse import prefill_with_drops
from ttf_vla.policies import OpenVLAPolicy
from ttf_vla.reuse import ImportanceFusion, ImportanceMasks

SETTINGS = ["vla-cache", "vla-cache+ttf", "ttf-kqv", "ttf-kqv:towers=1"]


def run(policy, frames, instruction=INSTRUCTION):
    records = []
    for frame in frames:
        policy.act(frame, instruction, KEY)
        records.append(policy.last)
    return records


def noise_frames(n: int, seed: int = 1) -> np.ndarray:
    """Every patch changes everywhere at every step: nothing is static, every pixel difference is large."""
    return np.random.default_rng(seed).integers(0, 256, size=(n, 224, 224, 3), dtype=np.uint8)


def assert_identical(a, b):
    assert a.token_ids == b.token_ids
    assert torch.equal(a.first_logits, b.first_logits)
    np.testing.assert_array_equal(a.action, b.action)


# --- the decoder: dropping rows keeps the true positions of the others -------------------------


def small_decoder() -> LlamaForCausalLM:
    torch.manual_seed(0)
    config = LlamaConfig(vocab_size=50, hidden_size=32, intermediate_size=64, num_hidden_layers=4,
                         num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=64)
    model = LlamaForCausalLM(config).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(0.1 * torch.randn_like(p) + (1.0 if p.ndim == 1 else 0.0))
    return model


@torch.no_grad()
def test_dropped_rows_keep_the_true_positions_of_the_others_with_exact_reused_kv(copy_cache):
    model = small_decoder()
    x = torch.randn(1, 12, 32, generator=torch.Generator().manual_seed(1))
    positions = torch.arange(12)
    previous = KVCache.for_config(model.config, 1, 12)
    reference = model(x, positions, previous, logits_for="all")  # "last step": identical frame

    # VLA-Cache style: rows leave at layers 1 and 2 (monotone), their K/V are the cache's from there on.
    cache = copy_cache(previous)
    drops = {1: torch.tensor([3, 4]), 2: torch.tensor([3, 4, 7])}
    logits, kept = prefill_with_drops(model, x, positions, cache, drops, logits_for="all")
    assert kept.tolist() == [0, 1, 2, 5, 6, 8, 9, 10, 11]
    torch.testing.assert_close(logits, reference[:, kept], atol=1e-5, rtol=0)
    # The dropped rows' K/V really come from the cache: other K/V there change the kept rows' logits.
    stale = copy_cache(previous)
    for layer in range(1, 4):
        stale.k[layer][:, :, [3, 4, 7]] += 1.0
    changed, _ = prefill_with_drops(model, x, positions, stale, drops, logits_for="all")
    assert (changed[:, -1] - reference[:, -1]).abs().max() > 1e-3

    # ttf-kqv style: rows that never enter (layer 0), gapped true positions against the cache.
    keep = torch.tensor([0, 1, 2, 5, 6, 8, 9, 10, 11])
    cache = copy_cache(previous)
    torch.testing.assert_close(model(x[:, keep], keep, cache, logits_for="all"), reference[:, keep], atol=1e-5, rtol=0)

    with pytest.raises(ValueError, match="last prefill row"):
        prefill_with_drops(model, x, positions, copy_cache(previous), {1: torch.tensor([11])})


# --- nothing reusable: bit-identical to the baseline ------------------------------------------


# vla-cache+ttf fuses its target share whatever the scene; with `cap` it may fuse only static patches.
@pytest.mark.parametrize("setting", ["vla-cache", "vla-cache+ttf:limit=cap", "ttf-kqv", "ttf-kqv:towers=1"])
def test_a_scene_that_changes_everywhere_gives_the_baseline_to_the_bit(tiny_checkpoint, setting):
    frames = noise_frames(4)
    baseline = run(OpenVLAPolicy(tiny_checkpoint), frames)
    policy = OpenVLAPolicy(tiny_checkpoint, setting=setting)
    records = run(policy, frames)
    for base, record in zip(baseline, records):
        assert record.kv_reused == [] and record.prefill_rows == 282
        assert_identical(base, record)
    if policy.fusion is not None:
        assert policy.stats.reused_slots == 0  # nothing static, pixels changed everywhere: nothing fused


@pytest.mark.parametrize("setting", ["ttf-kqv", "ttf-kqv:towers=1"])
def test_ttf_kqv_first_step_and_keyframes_are_the_baseline_to_the_bit(tiny_checkpoint, moving_frames, setting):
    baseline = run(OpenVLAPolicy(tiny_checkpoint), moving_frames)
    policy = OpenVLAPolicy(tiny_checkpoint, setting=setting)
    records = run(policy, moving_frames)
    keyframes = [i for i, r in enumerate(records) if r.is_keyframe]
    assert keyframes == [0, 3, 6]
    for i in keyframes:
        assert records[i].kv_reused == []
        assert_identical(baseline[i], records[i])
    for i in (1, 2, 4, 5):  # between keyframes the fused tokens skip the decoder
        fused_both = set.intersection(*(set(range(256)) - set(v) for v in records[i].recompute.values()))
        assert records[i].kv_reused == sorted(p + 1 for p in fused_both) != []
        assert records[i].prefill_rows == 282 - len(records[i].kv_reused)
        assert records[i].flops < baseline[i].flops


def test_vla_cache_first_step_after_reset_is_the_baseline_to_the_bit(tiny_checkpoint, moving_frames):
    baseline = run(OpenVLAPolicy(tiny_checkpoint), moving_frames[:1])
    policy = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache")
    run(policy, moving_frames[:3])
    assert policy.last.kv_reused  # a static background: VLA-Cache reuses
    policy.reset()
    assert_identical(baseline[0], run(policy, moving_frames[:1])[0])


# --- something reusable: exact K/V on identical frames -------------------------------------------


@pytest.mark.parametrize("setting", ["vla-cache", "ttf-kqv", "ttf-kqv:towers=1"])
def test_identical_frames_reuse_exact_kv_and_match_the_baseline(tiny_checkpoint, moving_frames, setting):
    frames = [moving_frames[0]] * 3
    baseline = run(OpenVLAPolicy(tiny_checkpoint), frames)
    records = run(OpenVLAPolicy(tiny_checkpoint, setting=setting), frames)
    for base, record in zip(baseline[1:], records[1:]):
        assert len(record.kv_reused) > 0
        torch.testing.assert_close(record.first_logits, base.first_logits, atol=1e-4, rtol=0)
        assert record.token_ids == base.token_ids
    if setting.startswith("ttf-kqv"):
        assert records[1].prefill_rows < 282 and records[1].flops < 0.7 * baseline[1].flops


def test_vla_cache_drops_follow_the_schedule(tiny_checkpoint, moving_frames):
    policy = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache")
    run(policy, [moving_frames[0]] * 2)
    step = policy.reuse.last
    assert sorted(step.drops) == [2, 6, 9, 11] and len(step.schedule) == 32
    sizes = [len(step.drops[layer]) for layer in (2, 6, 9, 11)]
    assert sizes == sorted(sizes) and sizes[0] >= 1
    for small, large in zip((2, 6, 9), (6, 9, 11)):  # monotone: once dropped, stays dropped
        assert step.drops[small] == step.drops[large][: len(step.drops[small])]
    assert all(1 <= p <= 256 for p in step.kv_positions)


# --- measured FLOPs ------------------------------------------------------------------------------


# off: the plain path; vla-cache+ttf: every-layer probes, dropped rows, fusion; ttf-kqv:towers=1: rows that
# skip the decoder and the towers' own attention loop. A keyframe and a reuse step each.
@pytest.mark.parametrize("setting", ["off", "vla-cache+ttf", "ttf-kqv:towers=1"])
def test_flops_equal_torch_flop_counter(tiny_checkpoint, moving_frames, setting):
    policy = OpenVLAPolicy(tiny_checkpoint, setting=setting)
    for frame in moving_frames[:2]:
        # The math SDPA backend decomposes attention into matmuls that FlopCounterMode sees.
        with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as reference:
            policy.act(frame, INSTRUCTION, KEY)
        assert policy.last.flops == reference.get_total_flops() > 0
        assert policy.last.to_json()["flops"] == policy.last.flops
        assert sum(policy.last.flops_by_phase.values()) == policy.last.flops
        assert set(policy.last.phase_ms) >= {"vision", "projector", "prefill", "decode"}


# --- state: per episode, per policy, no silent fallback ------------------------------------------


def test_a_reuse_step_without_its_previous_state_raises(tiny_checkpoint, moving_frames):
    policy = OpenVLAPolicy(tiny_checkpoint, setting="ttf-kqv")
    run(policy, moving_frames[:1])
    policy.reuse.cache = None
    with pytest.raises(RuntimeError, match="no previous decoder cache"):
        run(policy, moving_frames[1:2])
    assert policy.fusion.step == 1  # refused before any state changed

    policy = OpenVLAPolicy(tiny_checkpoint, setting="ttf-kqv:towers=1")
    run(policy, moving_frames[:1])
    policy.reuse.towers = None
    with pytest.raises(RuntimeError, match="no silent fallback"):
        run(policy, moving_frames[1:2])

    policy = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache")
    run(policy, moving_frames[:1])
    policy.reuse.importance = None
    with pytest.raises(RuntimeError, match="no previous attention"):
        run(policy, moving_frames[1:2])

    policy = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache+ttf")
    run(policy, moving_frames[:1])
    policy.reuse.cache = None
    with pytest.raises(RuntimeError, match="no previous decoder cache"):
        run(policy, moving_frames[1:2])
    assert policy.fusion.step == 1


def test_policies_sharing_a_checkpoint_do_not_interact(tiny_checkpoint, moving_frames):
    streams = [moving_frames[:3], moving_frames[4:]]
    alone = [run(OpenVLAPolicy(tiny_checkpoint, setting="vla-cache+ttf"), s) for s in streams]
    a, b = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache+ttf"), OpenVLAPolicy(tiny_checkpoint, setting="vla-cache+ttf")
    together = [[], []]
    for fa, fb in zip(*streams):
        together[0] += run(a, [fa])
        together[1] += run(b, [fb])
    for x, y in zip(alone[0] + alone[1], together[0] + together[1]):
        assert_identical(x, y)
        assert x.kv_reused == y.kv_reused and x.flops == y.flops


def test_ttf_disabled_leaves_the_reuse_state_alone(tiny_checkpoint, moving_frames):
    baseline = run(OpenVLAPolicy(tiny_checkpoint), moving_frames[:3])
    policy = OpenVLAPolicy(tiny_checkpoint, setting="ttf-kqv")
    run(policy, moving_frames[:1])
    cache = policy.reuse.cache
    with policy.ttf_disabled():
        off = run(policy, moving_frames[1:2])
    assert_identical(off[0], baseline[1])
    assert policy.reuse.cache is cache and policy.fusion.step == 1
    reference = run(OpenVLAPolicy(tiny_checkpoint, setting="ttf-kqv"), moving_frames[:2])
    resumed = run(policy, moving_frames[1:2])
    assert_identical(resumed[0], reference[1])


def test_a_new_prompt_length_keeps_the_vision_cache(tiny_checkpoint, moving_frames):
    policy = OpenVLAPolicy(tiny_checkpoint, setting="ttf-kqv")
    run(policy, moving_frames[:1])
    record = run(policy, moving_frames[1:2], instruction="pick up the ketchup")[0]
    assert record.kv_reused and policy.reuse.cache.capacity == policy.reuse.last.sequence + 7 != 282 + 7


def test_settings_that_do_not_fit_the_model_fail_at_construction(tiny_checkpoint):
    with pytest.raises(ValueError, match="VLA-Cache attention_layer has layer 40"):
        OpenVLAPolicy(tiny_checkpoint, setting="vla-cache:layer=40")
    with pytest.raises(ValueError, match="reuse_layers has layer 33"):
        OpenVLAPolicy(tiny_checkpoint, setting="vla-cache+ttf:layers=2/33")
    with pytest.raises(ValueError, match="attention_layer=40"):
        OpenVLAPolicy(tiny_checkpoint, setting="ttf-kqv:layer=40")


@torch.no_grad()
def test_vla_cache_can_measure_its_schedule_every_n_steps(tiny_checkpoint, moving_frames):
    every = run(OpenVLAPolicy(tiny_checkpoint, setting="vla-cache"), moving_frames[:5])
    policy = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache:entropy_every=3")
    sparse, schedules = [], []
    for frame in moving_frames[:5]:
        policy.act(frame, INSTRUCTION, KEY)
        sparse.append(policy.last)
        schedules.append(policy.reuse.last.schedule)
    probe = [r.flops_by_phase.get("probe", 0) for r in sparse]
    # Entropies measured at steps 0 and 3 only (every layer's Q K^T); in between only the importance layer's.
    assert min(probe[0], probe[3]) > 10 * max(probe[1], probe[2], probe[4]) > 0
    assert schedules[1] == schedules[2] == schedules[3] != schedules[4]  # steps 1-3 use step 0's schedule
    assert every[1].flops_by_phase["probe"] > 10 * probe[1]  # the default measures every step
    assert_identical(every[1], sparse[1])  # the same schedule, so the same step
    with pytest.raises(ValueError, match="entropy_every must be an integer >= 1"):
        OpenVLAPolicy(tiny_checkpoint, setting="vla-cache:entropy_every=0")


# --- which step runs a TTF state: what its mask source states, not its class ---------------------


class UndeclaredImportance(ImportanceMasks):
    reuse_setting = None  # VLA-Cache's masks, stated as plain TTF


class DeclaredDetectors(DetectorMasks):
    reuse_setting = "vla-cache+ttf"  # TTF's own masks, stated as following VLA-Cache's step


def model_inputs(checkpoint, frame):
    _, prompt, processed = OpenVLAPolicy(checkpoint)._prepare(frame, INSTRUCTION, KEY)
    return processed.pixel_values, torch.tensor([prompt]), processed.rgb


def test_the_plain_step_refuses_a_fusion_by_the_reuse_setting_it_states(tiny_checkpoint, moving_frames):
    model = tiny_checkpoint.model
    policy = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache+ttf")
    ttf, vla_cache = policy.setting.ttf, policy.setting.vla_cache
    pixel_values, ids, rgb = model_inputs(tiny_checkpoint, moving_frames[0])
    with pytest.raises(ValueError, match=r"from VLA-Cache's importance scores \(vla-cache\+ttf\); it runs within that "
                                         r"setting, one stream at a time: step it with models.openvla.reuse.reuse_step"):
        model.step(pixel_values, ids, fusion=policy.fusion, rgb=rgb)
    with pytest.raises(ValueError, match="one stream at a time: step it with models.openvla.reuse.reuse_step"):
        model.step_batch(pixel_values, ids, torch.tensor([ids.shape[1]]), [policy.fusion], rgb=rgb)
    assert policy.fusion.step == 0  # refused before any state changed
    declared = TemporalFusion(preset("libero"), source=DeclaredDetectors())
    with pytest.raises(ValueError, match=r"from TTF's pixel and attention detectors \(vla-cache\+ttf\)"):
        model.step(pixel_values, ids, fusion=declared, rgb=rgb)

    # Negative control: the same importance masks, stated as plain TTF, run in the plain step; with the
    # default target + importance they are TTF's attention-only masks with k = N - round(rate * N).
    undeclared, reference = TemporalFusion(ttf, source=UndeclaredImportance(vla_cache)), TemporalFusion(ttf)
    for frame in moving_frames[:3]:
        pixel_values, ids, rgb = model_inputs(tiny_checkpoint, frame)
        ours = model.step(pixel_values, ids, fusion=undeclared, rgb=rgb)
        theirs = model.step(pixel_values, ids, fusion=reference, rgb=rgb)
        assert torch.equal(ours.token_ids, theirs.token_ids) and torch.equal(ours.first_logits, theirs.first_logits)
        assert all(torch.equal(ours.fusion.recompute[t], theirs.fusion.recompute[t]) for t in ("dino", "siglip"))
    assert undeclared.stats.reused_slots == reference.stats.reused_slots > 0


def test_the_reuse_step_takes_the_fusion_its_setting_states(tiny_checkpoint, moving_frames):
    policy = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache+ttf")
    policy.fusion = TemporalFusion(policy.setting.ttf)
    with pytest.raises(ValueError, match="'vla-cache\\+ttf' needs a TTF state for vla-cache\\+ttf; this one's masks "
                                         "come from TTF's pixel and attention detectors"):
        run(policy, moving_frames[:1])
    vla_cache = policy.setting.vla_cache
    policy = OpenVLAPolicy(tiny_checkpoint, setting="ttf-kqv")
    policy.fusion = ImportanceFusion(policy.setting.ttf, vla_cache)
    with pytest.raises(ValueError, match="'ttf-kqv' needs a TTF state for plain TTF masks; this one's masks come from "
                                         "VLA-Cache's importance scores"):
        run(policy, moving_frames[:1])
    policy = OpenVLAPolicy(tiny_checkpoint, setting="vla-cache")
    policy.fusion = ImportanceFusion(OpenVLAPolicy(tiny_checkpoint, setting="vla-cache+ttf").setting.ttf, vla_cache)
    with pytest.raises(ValueError, match="'vla-cache' fuses no tokens: pass fusion=None"):
        run(policy, moving_frames[:1])
