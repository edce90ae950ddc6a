"""pi0's FLOPs by phase equal the matmul arithmetic of its shapes."""

from __future__ import annotations

from ttf_vla.measure import flops
from ttf_vla.fusion import CameraFusion, preset

from .conftest import PRIMARY, WRIST, query


def gemma_flops(size, rows, keys):
    """One pass of `rows` tokens through every layer of an expert, attending to `keys` keys."""
    per_row = size.width * (2 * size.num_heads + 2 * size.num_kv_heads) * size.head_dim + 3 * size.width * size.mlp_dim
    return size.depth * (2 * rows * per_row + 4 * size.num_heads * rows * keys * size.head_dim)


def test_each_phase_counts_what_ran(pi0):
    c = pi0.model.config
    images, tokens, mask, state, noise = query(pi0)
    meter = flops.Meter()
    with flops.metering(meter):
        pi0.model.step(images, None, tokens, mask, state, noise)
    prefix, suffix, w = c.prefix_length, 1 + c.chunk_size, c.expert.width
    assert set(meter.flops) == {"vision", "projector", "prefill", "suffix"}
    assert meter.flops["projector"] == 2 * 2 * 256 * c.vision.width * c.paligemma.width  # two cameras ran, not three
    g = c.paligemma  # the last layer stops at its K/V (nobody reads the prefix's outputs)
    skipped = (2 * prefix * 2 * g.width * g.num_heads * g.head_dim  # q and o projections
               + 2 * prefix * 3 * g.width * g.mlp_dim + 4 * g.num_heads * prefix * prefix * g.head_dim)
    assert meter.flops["prefill"] == gemma_flops(g, prefix, prefix) - skipped
    embed = 2 * (c.max_state_dim * w + c.chunk_size * (c.max_action_dim * w + 2 * w * w + w * w + w * c.max_action_dim))
    assert meter.flops["suffix"] == c.num_inference_steps * (gemma_flops(c.expert, suffix, prefix + suffix) + embed)
    v = c.vision
    per_image = 2 * 256 * (3 * 14 * 14) * v.width + v.depth * (2 * 256 * (4 * v.width ** 2 + 2 * v.width * v.mlp_dim)
                                                             + 4 * 256 * 256 * v.width)
    assert meter.flops["vision"] == 2 * per_image


def test_ttf_adds_the_probe_of_one_layer(pi0):
    c = pi0.model.config
    images, tokens, mask, state, noise = query(pi0)
    meter = flops.Meter()
    fusion = CameraFusion(preset("libero").replace(attention_layer=2), [PRIMARY, WRIST])
    with flops.metering(meter):
        pi0.model.step(images, None, tokens, mask, state, noise, fusion)
    assert meter.flops["probe"] == 2 * c.paligemma.num_heads * c.tokenizer_max_length * c.prefix_length * c.paligemma.head_dim
