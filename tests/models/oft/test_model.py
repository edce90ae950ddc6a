"""Our OFT forward against a reference assembled from the published facts (SPEC section 13): the towers'
second-to-last blocks through timm's own `get_intermediate_layers`, the sequence laid out by hand,
transformers' Llama with the attention made bidirectional, the reference's hidden-state slice, and the
head computed from its published key names."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from ttf_vla.measure import flops
from ttf_vla.models.oft import OpenVLAOFT, build_oft_model, oft_config

torch.set_num_threads(1)

CHUNK, ACTION = 8, 7


def hf_language_model(model: OpenVLAOFT):
    transformers = pytest.importorskip("transformers")
    c = model.config.vla.text
    hf = transformers.LlamaForCausalLM(transformers.LlamaConfig(
        vocab_size=c.vocab_size, hidden_size=c.hidden_size, intermediate_size=c.intermediate_size,
        num_hidden_layers=c.num_hidden_layers, num_attention_heads=c.num_attention_heads,
        num_key_value_heads=c.num_key_value_heads, rms_norm_eps=c.rms_norm_eps, rope_theta=c.rope_theta,
        max_position_embeddings=c.max_position_embeddings, tie_word_embeddings=False,
        attn_implementation="sdpa")).eval()
    hf.load_state_dict(model.vla.language_model.state_dict(), strict=True)
    return hf


def reference_actions(model: OpenVLAOFT, hf, pixel_values, input_ids, proprio, bidirectional: bool = True):
    vla = model.vla
    patches = []
    for camera in range(2):  # primary, then wrist: 6 channels each (DINO, then SigLIP)
        image = pixel_values[:, 6 * camera : 6 * camera + 6]
        towers = []
        for tower, channels in ((vla.vision_backbone.featurizer, image[:, :3]), (vla.vision_backbone.fused_featurizer, image[:, 3:])):
            (features,) = tower.get_intermediate_layers(channels, n={len(tower.blocks) - 2})
            towers.append(features)
        patches.append(vla.projector(torch.cat(towers, dim=-1)))
    w = dict(model.proprio_projector.state_dict())
    proprio_token = F.linear(F.gelu(F.linear(proprio, w["fc1.weight"], w["fc1.bias"])), w["fc2.weight"], w["fc2.bias"])
    table = vla.language_model.model.embed_tokens.weight
    b = input_ids.shape[0]
    sequence = torch.cat([table[input_ids[:, :1]], *patches, proprio_token[:, None], table[input_ids[:, 1:]],
                          torch.zeros(b, CHUNK * ACTION, table.shape[1]), table[torch.full((b, 1), 2)]], dim=1)
    s = sequence.shape[1]
    mask = torch.zeros(b, 1, s, s) if bidirectional else torch.ones(b, s, dtype=torch.long)
    hidden = hf.model(inputs_embeds=sequence, attention_mask=mask, use_cache=False,
                      output_hidden_states=True).hidden_states[-1]
    num_patches = 2 * 256 + 1  # with the proprio token, as the reference counts them
    num_prompt_tokens = input_ids.shape[1] - 1
    start = num_patches + num_prompt_tokens
    x = hidden[:, start : start + CHUNK * ACTION].reshape(b, CHUNK, -1)
    h = dict(model.action_head.state_dict())
    x = F.relu(F.linear(F.layer_norm(x, x.shape[-1:], h["model.layer_norm1.weight"], h["model.layer_norm1.bias"]),
                        h["model.fc1.weight"], h["model.fc1.bias"]))
    for i in range(2):
        p = f"model.mlp_resnet_blocks.{i}.ffn"
        x = x + F.relu(F.linear(F.layer_norm(x, x.shape[-1:], h[f"{p}.0.weight"], h[f"{p}.0.bias"]), h[f"{p}.1.weight"], h[f"{p}.1.bias"]))
    return F.linear(F.layer_norm(x, x.shape[-1:], h["model.layer_norm2.weight"], h["model.layer_norm2.bias"]),
                    h["model.fc2.weight"], h["model.fc2.bias"])


@torch.no_grad()
def test_forward_equals_the_bidirectional_transformers_reference(oft, inputs) -> None:
    hf = hf_language_model(oft.model)
    ours = oft.model.predict(*inputs)
    assert ours.shape == (1, CHUNK, ACTION)
    torch.testing.assert_close(ours, reference_actions(oft.model, hf, *inputs), atol=1e-5, rtol=0)
    # The test can tell: with stock (causal) attention the chunk is another one.
    assert (ours - reference_actions(oft.model, hf, *inputs, bidirectional=False)).abs().max() > 1e-3


@torch.no_grad()
def test_every_input_reaches_the_chunk(oft, inputs) -> None:
    """Each camera, the proprio and the instruction change the actions (bidirectional: even what comes after)."""
    pixel_values, ids, proprio = inputs
    base = oft.model.predict(pixel_values, ids, proprio)
    wrist = pixel_values.clone()
    wrist[:, 6:] += 0.5
    primary = pixel_values.clone()
    primary[:, :6] += 0.5
    other = torch.tensor([oft.tokenizer.prompt_ids("put the cup on the plate")])
    for changed in (oft.model.predict(wrist, ids, proprio), oft.model.predict(primary, ids, proprio),
                    oft.model.predict(pixel_values, ids, -proprio), oft.model.predict(pixel_values, other, proprio)):
        assert (changed - base).abs().max() > 1e-4


@torch.no_grad()
def test_a_batch_gives_each_row_its_own_chunk(oft, inputs) -> None:
    pixel_values, ids, proprio = inputs
    pixels2 = torch.cat([pixel_values, pixel_values.flip(-1)])
    proprio2 = torch.cat([proprio, proprio * 0.5])
    batched = oft.model.predict(pixels2, ids.expand(2, -1), proprio2)
    for row in range(2):
        single = oft.model.predict(pixels2[row : row + 1], ids, proprio2[row : row + 1])
        torch.testing.assert_close(batched[row : row + 1], single, atol=1e-5, rtol=0)


@torch.no_grad()
def test_flops_are_counted_per_phase(oft, inputs) -> None:
    with flops.metering(flops.Meter()) as meter:
        oft.model.predict(*inputs)
    assert {"vision", "projector", "prefill", "head"} <= set(meter.flops)
    head = oft.model.action_head.model
    rows = CHUNK  # one row per timestep: fc1, the two blocks, fc2
    expected = 2 * rows * (head.fc1.weight.numel() + sum(b.ffn[1].weight.numel() for b in head.mlp_resnet_blocks)
                           + head.fc2.weight.numel())
    assert meter.flops["head"] == expected
    assert "decode" not in meter.flops  # parallel decoding: one forward


def test_bad_inputs_say_what_is_accepted(oft, inputs) -> None:
    pixel_values, ids, proprio = inputs
    with pytest.raises(ValueError, match=r"pixel_values must be \[B, 12, H, W\] \(2 cameras"):
        oft.model.predict(pixel_values[:, :6], ids, proprio)
    with pytest.raises(ValueError, match=r"proprio must be \[B=1, 8\]"):
        oft.model.predict(pixel_values, ids, proprio[:, :7])
    with pytest.raises(ValueError, match="input_ids must be"):
        oft.model.predict(pixel_values, ids[0], proprio)
    with pytest.raises(ValueError, match="batch sizes differ"):
        oft.model.predict(pixel_values.expand(2, -1, -1, -1), ids, proprio)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="OFTConfig.chunk must be a positive int"):
        oft_config().replace(chunk=0)


def test_build_is_deterministic_per_seed() -> None:
    config = oft_config()
    a, b, c = build_oft_model(config, 0), build_oft_model(config, 0), build_oft_model(config, 1)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa["action_head.model.fc1.weight"], sc["action_head.model.fc1.weight"])
