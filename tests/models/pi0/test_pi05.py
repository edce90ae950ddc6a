"""pi0.5 on pi0's loader and tests: the chunk against a reference from independent parts (stock transformers'
SiglipVisionModel, Gemma attention projections, MLPs and PaliGemma's RMSNorms, the rotary embedding; the adaptive
RMSNorm, the gated residual and the time MLP written here from openpi's formula: x_hat (1 + scale) + shift, then
residual + branch * gate, with (scale, shift, gate) = chunk(dense(cond), 3)), recomputing the whole prefix + suffix
at every Euler step with no cache; negative controls (the gate left out, scale for 1 + scale); the prompt with the
discretised state; the checkpoint layout, its refusals; a TTF keyframe equals TTF-off bit for bit."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file, save_file

transformers = pytest.importorskip("transformers")
from transformers.models.gemma import modeling_gemma  # noqa: E402

from ttf_vla.fusion import CameraFusion, preset  # noqa: E402
from ttf_vla.measure import flops  # noqa: E402
from ttf_vla.models.openvla.checkpoint import CheckpointError  # noqa: E402
from ttf_vla.models.pi0 import (Pi0, Pi0Config, inspect_pi0_checkpoint, load_pi0_checkpoint,  # noqa: E402
                                make_pi0_checkpoint, random_pi0_checkpoint)
from ttf_vla.models.pi0.checkpoint import to_checkpoint  # noqa: E402
from ttf_vla.models.pi0.pi05 import discretise_state, pi05_prompt  # noqa: E402

from .test_flops import gemma_flops  # noqa: E402
from .test_parity import (EXPERT, LANG, Expert, cumsum_mask, euler, gemma_config, joint_attention,  # noqa: E402
                          reference_prefix, stock_projections, time_features)

TEXT = "pick up the alphabet soup and place it in the basket"
PRIMARY, WRIST = "observation.images.image", "observation.images.image2"


@pytest.fixture(scope="module")
def pi05():
    return random_pi0_checkpoint("tiny", seed=5, variant="pi05")


@pytest.fixture(scope="module")
def pi05_dir(tmp_path_factory):
    return make_pi0_checkpoint(tmp_path_factory.mktemp("pi05") / "checkpoint", seed=2, variant="pi05")


def state_of(seed, dim=8, pad=32):
    g = np.random.default_rng(seed)
    state = np.zeros(pad, dtype=np.float32)
    state[:dim] = g.uniform(-1.1, 1.1, dim)
    return state


def inputs(pi05, batch=1, seed=0, absent=("observation.images.empty_camera_0",), prompts=(TEXT,)):
    g = torch.Generator().manual_seed(seed)
    c = pi05.model.config
    images = {k: torch.rand(batch, 3, 224, 224, generator=g) * 2 - 1 for k in c.image_keys if k not in absent}
    masks = {k: torch.full((batch,), k not in absent) for k in c.image_keys}
    states = [state_of(seed + row) for row in range(batch)]
    tokens, lang = pi05.tokenizer.encode([prompts[i % len(prompts)] for i in range(batch)], states=states)
    noise = torch.randn(batch, c.chunk_size, c.max_action_dim, generator=g)
    return images, masks, tokens, lang, noise


class AdaptiveExpert:
    """The action expert's layers: stock Gemma projections and MLPs; its norms by the formula (`adaptive_norm`)."""

    def __init__(self, tensors, size, eps):
        self.config = gemma_config(size, eps)
        self.eps = eps
        self.layers = []
        for i in range(size.depth):
            p = f"{EXPERT}layers.{i}."
            attn, mlp = stock_projections(self.config, tensors, p, i)
            dense = [(tensors[f"{p}{n}.dense.weight"], tensors[f"{p}{n}.dense.bias"])
                     for n in ("input_layernorm", "post_attention_layernorm")]
            self.layers.append((dense[0], attn, dense[1], mlp))
        self.norm = (tensors[f"{EXPERT}norm.dense.weight"], tensors[f"{EXPERT}norm.dense.bias"])


def adaptive_norm(x, dense, cond, eps, one_plus=True):
    """openpi: modulation = dense(cond) [B, 3D] -> scale, shift, gate (thirds, in that order); x_hat (1 + scale) + shift."""
    weight, bias = dense
    scale, shift, gate = (cond @ weight.T + bias)[:, None].split(x.shape[-1], dim=-1)
    normed = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps)
    return normed * ((1 + scale) if one_plus else scale) + shift, gate


def reference_chunk(pi05, images, image_masks, tokens, lang_masks, noise, use_gate=True, one_plus=True):
    model = pi05.model
    c = model.config
    t = {k: v.float() for k, v in to_checkpoint(model.state_dict()).items()}
    language = Expert(t, LANG, c.paligemma, c.rms_norm_eps)
    expert = AdaptiveExpert(t, c.expert, c.rms_norm_eps)
    rotary = modeling_gemma.GemmaRotaryEmbedding(language.config)
    b = tokens.shape[0]
    prefix, prefix_pad = reference_prefix(c, t, images, image_masks, tokens, lang_masks)

    # The actions are one block after the bidirectional prefix: they see it and each other, it never sees them.
    s = c.chunk_size
    ar = torch.cat([torch.zeros_like(prefix_pad, dtype=torch.long), torch.tensor([[1] + [0] * (s - 1)]).expand(b, -1)], 1)
    pad = torch.cat([prefix_pad, torch.ones(b, s, dtype=torch.bool)], 1)
    additive = torch.where(cumsum_mask(pad, ar), 0.0, -2.3819763e38)[:, None]
    positions = torch.cumsum(pad.long(), 1) - 1

    def lin(x, name):
        return F.linear(x, t[name + ".weight"], t[name + ".bias"])

    def velocity(x, time):
        cond = F.silu(lin(F.silu(lin(time_features(c, time), "time_mlp_in")), "time_mlp_out"))  # LeRobot's embed_suffix
        suffix = lin(x, "action_in_proj")
        hs, p = [prefix, suffix], prefix.shape[1]
        for layer in range(c.num_layers):
            lp, ep = language.layers[layer], expert.layers[layer]
            ln = lp[0](hs[0])
            en, egate1 = adaptive_norm(hs[1], ep[0], cond, c.rms_norm_eps, one_plus)
            out = joint_attention(c, ((lp[1], ln), (ep[1], en)), positions, additive, rotary)
            h0 = hs[0] + lp[1].o_proj(out[:, :p])
            h0 = h0 + lp[3](lp[2](h0))
            branch = ep[1].o_proj(out[:, p:])
            h1 = hs[1] + (branch * egate1 if use_gate else branch)
            en, egate2 = adaptive_norm(h1, ep[2], cond, c.rms_norm_eps, one_plus)
            h1 = h1 + (ep[3](en) * egate2 if use_gate else ep[3](en))
            hs = [h0, h1]
        final, _ = adaptive_norm(hs[1], expert.norm, cond, c.rms_norm_eps, one_plus)
        return lin(final, "action_out_proj")

    return euler(c, velocity, noise)


# ---------------------------------------------------------------------------------------------- parity


def test_the_pi05_chunk_equals_the_reference_on_random_weights(pi05):
    images, masks, tokens, lang, noise = inputs(pi05)
    with torch.no_grad():
        expected = reference_chunk(pi05, images, masks, tokens, lang, noise)
    ours = pi05.model.step(images, masks, tokens, lang, None, noise).actions
    assert ours.shape == (1, 50, 32)
    print(f"pi0.5 parity: max |difference| {float((ours - expected).abs().max()):.3g}")
    torch.testing.assert_close(ours, expected, atol=1e-5, rtol=0)
    assert expected.abs().max() > 0.1


def test_a_pi05_batch_with_different_prompts_states_and_cameras_equals_the_reference(pi05):
    images, masks, tokens, lang, noise = inputs(pi05, batch=2, prompts=(TEXT, "turn on the stove"))
    masks[WRIST] = torch.tensor([True, False])
    assert not torch.equal(lang[0], lang[1])  # padded differently: positions differ per row
    with torch.no_grad():
        expected = reference_chunk(pi05, images, masks, tokens, lang, noise)
    ours = pi05.model.step(images, masks, tokens, lang, None, noise).actions
    torch.testing.assert_close(ours, expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("control", [dict(use_gate=False), dict(one_plus=False)], ids=["no-gate", "scale-not-1+scale"])
def test_the_comparison_catches_a_wrong_adaptive_norm(pi05, control):
    images, masks, tokens, lang, noise = inputs(pi05)
    with torch.no_grad():
        wrong = reference_chunk(pi05, images, masks, tokens, lang, noise, **control)
    ours = pi05.model.step(images, masks, tokens, lang, None, noise).actions
    difference = float((ours - wrong).abs().max())
    print(f"negative control {control}: max |difference| {difference:.3g}")
    assert difference > 1e-3


def test_the_state_moves_the_chunk_only_through_the_prompt(pi05):
    images, masks, tokens, lang, noise = inputs(pi05)
    other, other_lang = pi05.tokenizer.encode(TEXT, states=-state_of(0))
    a = pi05.model.step(images, masks, tokens, lang, None, noise).actions
    b = pi05.model.step(images, masks, other, other_lang, None, noise).actions
    assert float((a - b).abs().max()) > 1e-3
    with pytest.raises(ValueError, match="pi0.5 reads the state from its prompt"):
        pi05.model.step(images, masks, tokens, lang, torch.zeros(1, 32), noise)


# ---------------------------------------------------------------------------------------------- the prompt


def test_the_state_is_binned_as_processor_pi05_bins_it():
    # 256 bins of width 1/128 over [-1, 1): -1 below the range, 255 at and above its last edge; 0 is bin 128.
    values = np.array([-1.5, -1.0, -1.0 + 1 / 128, 0.0, 0.004, 1 - 1 / 128, 1.0, 2.0])
    assert discretise_state(values).tolist() == [-1, 0, 1, 128, 128, 255, 255, 255]
    state = np.zeros(32, dtype=np.float32)
    state[:3] = [-0.5, 0.25, 1.0]
    prompt = pi05_prompt("  put_the bowl\non the plate ", state)
    assert prompt == "Task: put the bowl on the plate, State: 64 160 255 " + " ".join(["128"] * 29) + ";\nAction: "


def test_the_prompt_is_bos_and_the_text_padded_to_200(pi05):
    tok = pi05.tokenizer
    state = state_of(3)
    tokens, mask = tok.encode(TEXT, states=state)
    text_ids = tok.tokenizer.encode(pi05_prompt(TEXT, state), add_special_tokens=False).ids
    n = 1 + len(text_ids)
    assert tokens.shape == mask.shape == (1, 200) and int(mask.sum()) == n < 200
    assert tokens[0, :n].tolist() == [2] + text_ids and not tokens[0, n:].any() and not mask[0, n:].any()
    with pytest.raises(ValueError, match="carries the state"):
        tok.encode(TEXT)
    with pytest.raises(ValueError, match="2 instructions but 1 states"):
        tok.encode([TEXT, TEXT], states=[state])


# ---------------------------------------------------------------------------------------------- the checkpoint


def test_the_pi05_layout_round_trips_with_lerobots_names(pi05_dir):
    config = json.loads((pi05_dir / "config.json").read_text())
    assert config["type"] == "pi05" and config["tokenizer_max_length"] == 200
    assert config["normalization_mapping"] == {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "QUANTILES"}
    with safe_open(str(pi05_dir / "model.safetensors"), framework="pt") as f:
        names = set(f.keys())
    e = "model." + EXPERT
    assert {e + "layers.0.input_layernorm.dense.weight", e + "layers.3.post_attention_layernorm.dense.bias",
            e + "norm.dense.weight", "model.time_mlp_in.weight", "model.time_mlp_out.bias"} <= names
    assert not any(k.startswith(("model.state_proj", "model.action_time_mlp")) for k in names)
    assert not any(k.startswith(e) and k.endswith("layernorm.weight") for k in names) and e + "norm.weight" not in names
    with safe_open(str(pi05_dir / "model.safetensors"), framework="pt") as f:
        assert tuple(f.get_slice(e + "layers.0.input_layernorm.dense.weight").get_shape()) == (96, 32)  # 3 x width
    steps = [s["registry_name"] for s in json.loads((pi05_dir / "policy_preprocessor.json").read_text())["steps"]]
    assert steps.index("normalizer_processor") < steps.index("pi05_prepare_state_tokenizer_processor_step") \
        < steps.index("tokenizer_processor")
    stats = load_file(str(pi05_dir / "policy_preprocessor_step_2_normalizer_processor.safetensors"))
    assert {"observation.state.q01", "observation.state.q99", "action.q01", "action.q99"} <= set(stats)

    loaded = load_pi0_checkpoint(pi05_dir, dtype=torch.float32)
    assert loaded.model.config.pi05 and loaded.tokenizer.pi05 and loaded.tokenizer.max_length == 200
    assert inspect_pi0_checkpoint(pi05_dir) == loaded.model.config
    np.testing.assert_allclose(loaded.stats["action"]["q99"], [0.8, 0.85, 0.9, 0.12, 0.16, 0.2, 1.0], rtol=1e-6)
    fresh = random_pi0_checkpoint("tiny", seed=2, variant="pi05").model
    for name, tensor in fresh.state_dict().items():
        assert torch.equal(loaded.model.state_dict()[name], tensor), name
    bf16 = load_pi0_checkpoint(pi05_dir)  # LeRobot keeps the adaptive norms' dense and the projections in fp32
    assert bf16.model.expert.layers[0].input_layernorm.dense.weight.dtype == torch.float32
    assert bf16.model.time_mlp_in.weight.dtype == torch.float32
    assert bf16.model.expert.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16
    images, masks, tokens, lang, noise = inputs(loaded)
    half = bf16.model.step(images, masks, tokens, lang, None, noise).actions  # bf16 tokens meet fp32 conditions
    full = loaded.model.step(images, masks, tokens, lang, None, noise).actions
    assert half.dtype == torch.float32 and 0 < float((half - full).abs().max()) < 0.1 * float(full.abs().max())


def copy(src, tmp_path):
    return shutil.copytree(src, tmp_path / "copy")


def test_pi0_weights_under_a_pi05_config_are_named(pi05_dir, tmp_path):
    path = copy(pi05_dir, tmp_path)
    tensors = load_file(str(path / "model.safetensors"))
    save_file({**tensors, "model.state_proj.weight": torch.zeros(32, 32)}, str(path / "model.safetensors"))
    message = "holds pi0's weights .e.g. model.state_proj.weight. but config.json says type 'pi05'"
    with pytest.raises(CheckpointError, match=message):
        inspect_pi0_checkpoint(path)


def test_missing_quantiles_are_named(pi05_dir, tmp_path):
    path = copy(pi05_dir, tmp_path)
    file = path / "policy_preprocessor_step_2_normalizer_processor.safetensors"
    save_file({k: v for k, v in load_file(str(file)).items() if k != "observation.state.q99"}, str(file))
    with pytest.raises(CheckpointError, match="has no observation.state.q99: pi05 normalises observation.state with QUANTILES"):
        inspect_pi0_checkpoint(path)


@pytest.mark.parametrize("change, message", [
    (lambda c: {**c, "normalization_mapping": {**c["normalization_mapping"], "ACTION": "MEAN_STD"}},
     "ACTION is 'MEAN_STD'; pi05 here reads QUANTILES"),
    (lambda c: {**c, "rtc_config": {"enabled": True}}, "real-time chunking .* is not implemented here"),
    (lambda c: {**c, "dtype": "half"}, "dtype 'half' is unknown; accepted: bfloat16, float32"),
    (lambda c: {**c, "action_expert_variant": "gemma_1b"}, "action_expert_variant 'gemma_1b' is unknown"),
])
def test_a_bad_pi05_config_is_refused_by_name(pi05_dir, tmp_path, change, message):
    path = copy(pi05_dir, tmp_path)
    (path / "config.json").write_text(json.dumps(change(json.loads((path / "config.json").read_text()))))
    with pytest.raises(CheckpointError, match=message):
        inspect_pi0_checkpoint(path)
    assert inspect_pi0_checkpoint(pi05_dir).pi05  # the file as written is accepted


# ---------------------------------------------------------------------------------------------- TTF


def test_a_pi05_keyframe_equals_the_ttf_off_step_bit_for_bit(pi05):
    ttf = CameraFusion(preset("libero").replace(attention_layer=2), [PRIMARY, WRIST], keep_history=True)
    images, _, tokens, lang, noise = inputs(pi05)
    images = {k: images[k] for k in (PRIMARY, WRIST)}
    for t in range(4):  # keyframes at 0 and 3
        frame = {c: x.clone() for c, x in images.items()}
        for x in frame.values():
            x[:, :, :28] = (x[:, :, :28] + 0.3 * t).clamp(-1, 1)
        out = pi05.model.step(frame, None, tokens, lang, None, noise, ttf)
        off = pi05.model.step(frame, None, tokens, lang, None, noise).actions
        assert all(s.is_keyframe for s in out.fusion.values()) == (t % 3 == 0)
        if t % 3 == 0:
            assert torch.equal(out.actions, off)
        else:
            assert sum(int(s.reused["siglip"]) for s in out.fusion.values()) > 0
            assert not torch.equal(out.actions, off)


def test_the_pi05_suffix_counts_its_flops(pi05):
    """No state token and no action-time MLP over the chunk: the time MLP runs once per step on the condition, and
    each adaptive norm's dense (2 per layer + the final) once per step too."""
    c = pi05.model.config
    images, masks, tokens, lang, noise = inputs(pi05)
    meter = flops.Meter()
    with flops.metering(meter):
        pi05.model.step(images, masks, tokens, lang, None, noise)
    w, chunk = c.expert.width, c.chunk_size
    embed = 2 * (chunk * c.max_action_dim * w + 2 * w * w + chunk * w * c.max_action_dim)
    norms = (2 * c.expert.depth + 1) * 2 * w * 3 * w
    assert meter.flops["suffix"] == c.num_inference_steps * (gemma_flops(c.expert, chunk, c.prefix_length + chunk)
                                                              + embed + norms)


@pytest.mark.parametrize("edit, message", [
    (lambda steps: [s for s in steps if s["registry_name"] != "pi05_prepare_state_tokenizer_processor_step"],
     "has no 'pi05_prepare_state_tokenizer_processor_step' step"),
    (lambda steps: [{**s, "config": {**s["config"], "norm_map": {**s["config"]["norm_map"], "STATE": "MEAN_STD"}}}
                    if s["registry_name"] == "normalizer_processor" else s for s in steps],
     "norm_map STATE is 'MEAN_STD'; pi05 here reads QUANTILES"),
    (lambda steps: [{**s, "config": {"max_state_dim": 16, "task_key": "task"}}
                    if s["registry_name"] == "pi05_prepare_state_tokenizer_processor_step" else s for s in steps],
     "pads the state to 16, config.json's max_state_dim is 32"),
])
def test_a_preprocessor_that_is_not_pi05s_is_named(pi05_dir, tmp_path, edit, message):
    path = copy(pi05_dir, tmp_path)
    file = path / "policy_preprocessor.json"
    pipeline = json.loads(file.read_text())
    file.write_text(json.dumps({**pipeline, "steps": edit(pipeline["steps"])}))
    with pytest.raises(CheckpointError, match=message):
        inspect_pi0_checkpoint(path)


def test_the_real_pi05_config_has_lerobots_sizes_and_names():
    """PI05Config's defaults (gemma_2b + gemma_300m, 200 tokens) on the meta device: the adaptive norms' dense is
    [3 x 1024, 1024] (37 of them: 2 per layer + the final), the time MLP 1024 -> 1024; against pi0 it drops the state
    token and the action-time MLP's concatenated input."""
    features = {"input_features": {PRIMARY: {"type": "VISUAL", "shape": [3, 256, 256]},
                                   WRIST: {"type": "VISUAL", "shape": [3, 256, 256]},
                                   "observation.state": {"type": "STATE", "shape": [8]}},
                "output_features": {"action": {"type": "ACTION", "shape": [7]}}, "empty_cameras": 1}
    config = Pi0Config.from_dict({"type": "pi05", **features})
    assert config.pi05 and config.tokenizer_max_length == 200 and config.norm_modes["STATE"] == "QUANTILES"
    with torch.device("meta"):
        shapes = {k: tuple(v.shape) for k, v in to_checkpoint(Pi0(config).state_dict()).items()}
        pi0_model = Pi0(Pi0Config.from_dict({"type": "pi0", **features}))
        pi0 = {k: tuple(v.shape) for k, v in to_checkpoint(pi0_model.state_dict()).items()}
    assert shapes[EXPERT + "layers.17.input_layernorm.dense.weight"] == (3072, 1024)
    assert shapes[EXPERT + "norm.dense.bias"] == (3072,) and shapes["time_mlp_in.weight"] == (1024, 1024)
    assert shapes[LANG + "layers.0.input_layernorm.weight"] == (2048,)  # PaliGemma's norms stay plain
    assert sum(k.endswith(".dense.weight") for k in shapes) == 37
    count = lambda table: sum(torch.Size(s).numel() for s in table.values())  # noqa: E731
    # state_proj; time_mlp_in's input is the time alone (1024, not action ++ time 2048); the plain norms' weights
    removed = (32 * 1024 + 1024) + (2048 - 1024) * 1024 + 37 * 1024
    added = 37 * (3072 * 1024 + 3072)  # the adaptive norms' dense
    assert count(shapes) - count(pi0) == added - removed
