"""pi0's action chunk against a reference built from independent parts: stock transformers' SiglipVisionModel and
Gemma layers (GemmaRMSNorm, GemmaMLP, the rotary embedding, apply_rotary_pos_emb, GemmaAttention's projections),
with the weights read by the checkpoint's own names, the prefix-LM mask laid out by hand from the published rule,
the sine-cosine time embedding and the Euler loop written from openpi's formulas, and no KV cache: the whole
prefix + suffix is recomputed at every denoising step. LeRobot's own code needs a patched transformers, so it
cannot be the reference (SPEC 15)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

transformers = pytest.importorskip("transformers")
from transformers import GemmaConfig, SiglipVisionConfig, SiglipVisionModel  # noqa: E402
from transformers.models.gemma import modeling_gemma  # noqa: E402

from ttf_vla.models.pi0 import random_pi0_checkpoint  # noqa: E402
from ttf_vla.models.pi0.checkpoint import VISION_CHECKPOINT, to_checkpoint  # noqa: E402

LANG = "paligemma_with_expert.paligemma.model.language_model."
EXPERT = "paligemma_with_expert.gemma_expert.model."
TEXT = "pick up the alphabet soup and place it in the basket"


@pytest.fixture(scope="module")
def pi0():
    return random_pi0_checkpoint("tiny", seed=3)


def gemma_config(size, eps):
    return GemmaConfig(hidden_size=size.width, intermediate_size=size.mlp_dim, num_hidden_layers=size.depth,
                       num_attention_heads=size.num_heads, num_key_value_heads=size.num_kv_heads, head_dim=size.head_dim,
                       hidden_act="gelu_pytorch_tanh", rms_norm_eps=eps, vocab_size=8)


def stock_projections(config, tensors, p, i):
    """Layer i's attention projections and MLP as stock transformers modules, the weights read by the checkpoint's
    names (`p`: the layer's prefix)."""
    attn = modeling_gemma.GemmaAttention(config, layer_idx=i)
    mlp = modeling_gemma.GemmaMLP(config)
    for name in ("q_proj", "k_proj", "v_proj", "o_proj"):
        getattr(attn, name).weight.data.copy_(tensors[f"{p}self_attn.{name}.weight"])
    for name in ("gate_proj", "up_proj", "down_proj"):
        getattr(mlp, name).weight.data.copy_(tensors[f"{p}mlp.{name}.weight"])
    return attn, mlp


class Expert:
    """One expert's layers as stock transformers modules, the weights read from the checkpoint's names."""

    def __init__(self, tensors, prefix, size, eps):
        self.config = gemma_config(size, eps)
        self.layers = []
        for i in range(size.depth):
            p = f"{prefix}layers.{i}."
            attn, mlp = stock_projections(self.config, tensors, p, i)
            norms = [modeling_gemma.GemmaRMSNorm(size.width, eps=eps) for _ in range(2)]
            norms[0].weight.data.copy_(tensors[f"{p}input_layernorm.weight"])
            norms[1].weight.data.copy_(tensors[f"{p}post_attention_layernorm.weight"])
            self.layers.append((norms[0], attn, norms[1], mlp))
        self.norm = modeling_gemma.GemmaRMSNorm(size.width, eps=eps)
        self.norm.weight.data.copy_(tensors[f"{prefix}norm.weight"])


def cumsum_mask(pad, ar):
    """The published rule, by hand: token i sees token j iff both are real and cumsum(ar)[j] <= cumsum(ar)[i]."""
    b, n = pad.shape
    c = torch.cumsum(ar, dim=1)
    mask = torch.zeros(b, n, n, dtype=torch.bool)
    for row in range(b):
        for i in range(n):
            mask[row, i] = pad[row] & pad[row, i] & (c[row] <= c[row, i])
    return mask


def reference_prefix(c, t, images, image_masks, tokens, lang_masks):
    """The prefix's rows and pad mask: stock SigLIP per camera slot (a masked camera's image is -1 everywhere, as
    LeRobot pads it), the projector, then the prompt's embeddings scaled by sqrt(width)."""
    vcfg = SiglipVisionConfig(hidden_size=c.vision.width, intermediate_size=c.vision.mlp_dim,
                              num_hidden_layers=c.vision.depth, num_attention_heads=c.vision.num_heads,
                              image_size=c.image_size, patch_size=c.vision.patch_size, hidden_act="gelu_pytorch_tanh",
                              layer_norm_eps=c.layer_norm_eps, vision_use_head=False, attn_implementation="eager")
    siglip = SiglipVisionModel(vcfg).eval()
    siglip.load_state_dict({k[len(VISION_CHECKPOINT):]: v for k, v in t.items() if k.startswith(VISION_CHECKPOINT)},
                           strict=True)
    proj = "paligemma_with_expert.paligemma.model.multi_modal_projector.linear."
    b, n = tokens.shape[0], c.num_patches
    embs, pads = [], []
    for name in c.image_keys:
        pixels = images.get(name, torch.full((b, 3, c.image_size, c.image_size), -1.0))
        embs.append(F.linear(siglip(pixel_values=pixels).last_hidden_state, t[proj + "weight"], t[proj + "bias"]))
        pads.append(image_masks[name][:, None].expand(b, n))
    embs.append(F.embedding(tokens, t[LANG + "embed_tokens.weight"]) * math.sqrt(c.paligemma.width))
    pads.append(lang_masks)
    return torch.cat(embs, 1), torch.cat(pads, 1)


def time_features(c, time):
    """openpi's sine-cosine embedding of t [B], by the published formula (periods from min to max, geometric)."""
    half = c.expert.width // 2
    period = c.min_period * (c.max_period / c.min_period) ** (torch.arange(half, dtype=torch.float64) / (half - 1))
    angle = time.double()[:, None] * 2 * math.pi / period[None]
    return torch.cat([angle.sin(), angle.cos()], 1).float()


def joint_attention(c, parts, positions, additive, rotary):
    """One attention over both experts' rows: each (attention module, its normed rows) projects its own; rotary at
    `positions`, grouped K/V repeated, the additive mask; the output rows in the same order."""
    b, hd, heads, kv = parts[0][1].shape[0], c.paligemma.head_dim, c.paligemma.num_heads, c.paligemma.num_kv_heads
    q = torch.cat([a.q_proj(h).view(b, -1, heads, hd) for a, h in parts], 1).transpose(1, 2)
    k = torch.cat([a.k_proj(h).view(b, -1, kv, hd) for a, h in parts], 1).transpose(1, 2)
    v = torch.cat([a.v_proj(h).view(b, -1, kv, hd) for a, h in parts], 1).transpose(1, 2)
    cos, sin = rotary(v, positions)
    q, k = modeling_gemma.apply_rotary_pos_emb(q, k, cos, sin, unsqueeze_dim=1)
    k, v = k.repeat_interleave(heads // kv, 1), v.repeat_interleave(heads // kv, 1)
    probs = (q @ k.transpose(-1, -2) * hd ** -0.5 + additive).softmax(-1)
    return (probs @ v).transpose(1, 2).reshape(b, -1, heads * hd)


def euler(c, velocity, noise):
    """x from t = 1 (noise) to 0 in num_inference_steps steps: x += dt * v(x, t)."""
    b, x, dt = noise.shape[0], noise.clone(), -1.0 / c.num_inference_steps
    for i in range(c.num_inference_steps):
        x = x + dt * velocity(x, torch.full((b,), 1.0 + i * dt))
    return x


def reference_chunk(pi0, images, image_masks, tokens, lang_masks, state, noise, causal_prefix=False, causal_actions=False):
    model = pi0.model
    c = model.config
    t = {k: v.float() for k, v in to_checkpoint(model.state_dict()).items()}
    language = Expert(t, LANG, c.paligemma, c.rms_norm_eps)
    expert = Expert(t, EXPERT, c.expert, c.rms_norm_eps)
    rotary = modeling_gemma.GemmaRotaryEmbedding(language.config)
    b = tokens.shape[0]
    prefix, prefix_pad = reference_prefix(c, t, images, image_masks, tokens, lang_masks)
    prefix_ar = torch.ones_like(prefix_pad, dtype=torch.long) if causal_prefix else torch.zeros_like(prefix_pad, dtype=torch.long)

    def lin(x, name):
        return F.linear(x, t[name + ".weight"], t[name + ".bias"])

    def velocity(x, time):
        a = lin(x, "action_in_proj")
        temb = time_features(c, time)
        h = lin(F.silu(lin(torch.cat([a, temb[:, None].expand_as(a)], 2), "action_time_mlp_in")), "action_time_mlp_out")
        suffix = torch.cat([lin(state, "state_proj")[:, None], h], 1)
        s = suffix.shape[1]
        ar = torch.cat([prefix_ar, torch.tensor([[1, 1] + [0] * (s - 2)]).expand(b, -1)], 1)
        if causal_actions:  # the negative control's suffix: each action sees only the actions before it
            ar = torch.cat([prefix_ar, torch.ones(b, s, dtype=torch.long)], 1)
        pad = torch.cat([prefix_pad, torch.ones(b, s, dtype=torch.bool)], 1)
        mask = cumsum_mask(pad, ar)
        positions = torch.cumsum(pad.long(), 1) - 1
        additive = torch.where(mask, 0.0, -2.3819763e38)[:, None]
        hs = [prefix, suffix]
        p = prefix.shape[1]
        for layer in range(c.num_layers):
            parts = [e.layers[layer] for e in (language, expert)]
            normed = [part[0](h) for part, h in zip(parts, hs)]
            out = joint_attention(c, [(pt[1], x) for pt, x in zip(parts, normed)], positions, additive, rotary)
            new = []
            for pt, h, o in zip(parts, hs, (out[:, :p], out[:, p:])):
                h = h + pt[1].o_proj(o)
                new.append(h + pt[3](pt[2](h)))
            hs = new
        return lin(expert.norm(hs[1])[:, -c.chunk_size:], "action_out_proj")

    return euler(c, velocity, noise)


def inputs(pi0, batch=1, seed=0, absent=("observation.images.empty_camera_0",), prompts=(TEXT,)):
    g = torch.Generator().manual_seed(seed)
    c = pi0.model.config
    images = {k: torch.rand(batch, 3, 224, 224, generator=g) * 2 - 1 for k in c.image_keys if k not in absent}
    masks = {k: torch.full((batch,), k not in absent) for k in c.image_keys}
    tokens, lang = pi0.tokenizer.encode([prompts[i % len(prompts)] for i in range(batch)])
    state = torch.zeros(batch, c.max_state_dim)
    state[:, : c.state_dim] = torch.randn(batch, c.state_dim, generator=g)
    noise = torch.randn(batch, c.chunk_size, c.max_action_dim, generator=g)
    return images, masks, tokens, lang, state, noise


def test_the_chunk_equals_the_reference_on_random_weights(pi0):
    images, masks, tokens, lang, state, noise = inputs(pi0)
    with torch.no_grad():
        expected = reference_chunk(pi0, images, masks, tokens, lang, state, noise)
    ours = pi0.model.step(images, masks, tokens, lang, state, noise).actions
    assert ours.shape == (1, 50, 32)
    print(f"parity: max |difference| {float((ours - expected).abs().max()):.3g}")
    torch.testing.assert_close(ours, expected, atol=1e-5, rtol=0)
    assert expected.abs().max() > 0.1  # a chunk that moves, not a vanishing one


def test_a_batch_with_different_prompts_and_cameras_per_row_equals_the_reference(pi0):
    """Rows padded differently have different positions (cumsum of their own pad masks), and a camera masked in
    one row only: each row must still match."""
    images, masks, tokens, lang, state, noise = inputs(pi0, batch=2, prompts=(TEXT, "turn on the stove"))
    masks["observation.images.image2"] = torch.tensor([True, False])
    with torch.no_grad():
        expected = reference_chunk(pi0, images, masks, tokens, lang, state, noise)
    ours = pi0.model.step(images, masks, tokens, lang, state, noise).actions
    torch.testing.assert_close(ours, expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("control", ["causal_prefix", "causal_actions"])
def test_the_comparison_catches_a_wrong_mask(pi0, control):
    images, masks, tokens, lang, state, noise = inputs(pi0)
    with torch.no_grad():
        wrong = reference_chunk(pi0, images, masks, tokens, lang, state, noise, **{control: True})
    ours = pi0.model.step(images, masks, tokens, lang, state, noise).actions
    difference = float((ours - wrong).abs().max())
    print(f"negative control {control}: max |difference| {difference:.3g}")
    assert difference > 1e-3
