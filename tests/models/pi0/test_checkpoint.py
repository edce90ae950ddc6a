"""pi0 checkpoint directories in LeRobot's layout: the round trip, openpi's unprefixed names, the real sizes, and
each named refusal."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from ttf_vla.models.openvla import CheckpointError
from ttf_vla.models.pi0 import (Pi0, Pi0Config, build_pi0_model, inspect_pi0_checkpoint, is_pi0_checkpoint,
                                load_pi0_checkpoint, pi0_config)
from ttf_vla.models.pi0.checkpoint import to_checkpoint

from .conftest import EMPTY, PRIMARY, WRIST, query

V = "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model."
L = "model.paligemma_with_expert.paligemma.model.language_model."
E = "model.paligemma_with_expert.gemma_expert.model."


def copy(pi0_dir, tmp_path):
    return shutil.copytree(pi0_dir, tmp_path / "copy")


def test_the_saved_layout_is_lerobots(pi0_dir):
    files = sorted(p.name for p in pi0_dir.iterdir())
    assert files == ["config.json", "model.safetensors", "policy_postprocessor.json",
                     "policy_postprocessor_step_0_unnormalizer_processor.safetensors", "policy_preprocessor.json",
                     "policy_preprocessor_step_5_normalizer_processor.safetensors", "tokenizer.json"]
    config = json.loads((pi0_dir / "config.json").read_text())
    assert config["type"] == "pi0" and config["empty_cameras"] == 1 and config["tokenizer_max_length"] == 48
    assert list(config["input_features"]) == [PRIMARY, WRIST, "observation.state"]
    with safe_open(str(pi0_dir / "model.safetensors"), framework="pt") as f:
        shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    assert shapes[V + "encoder.layers.0.self_attn.q_proj.weight"] == (32, 32)
    assert shapes[V + "embeddings.position_embedding.weight"] == (256, 32)
    assert shapes[L + "layers.0.self_attn.k_proj.weight"] == (16, 64)  # one K/V head
    assert shapes[E + "layers.3.mlp.gate_proj.weight"] == (64, 32)
    assert shapes["model.paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight"] == (64, 32)
    assert shapes["model.action_time_mlp_in.weight"] == (32, 64) and shapes["model.state_proj.weight"] == (32, 32)
    stats = load_file(str(pi0_dir / "policy_preprocessor_step_5_normalizer_processor.safetensors"))
    assert {"observation.state.mean", "observation.state.std", "action.mean", "action.std"} <= set(stats)


def test_round_trip_loads_the_same_weights_and_answers_the_same(pi0_dir):
    loaded = load_pi0_checkpoint(pi0_dir, dtype=torch.float32)
    built = build_pi0_model(pi0_config("tiny"), seed=0)
    for name, tensor in built.state_dict().items():
        assert torch.equal(loaded.model.state_dict()[name], tensor), name
    images, tokens, mask, state, noise = query(loaded)
    assert torch.equal(loaded.model.step(images, None, tokens, mask, state, noise).actions,
                       built.step(images, None, tokens, mask, state, noise).actions)
    assert inspect_pi0_checkpoint(pi0_dir) == loaded.model.config
    assert loaded.stats["observation.state"]["mean"].shape == (8,) and loaded.stats["action"]["std"].shape == (7,)
    assert loaded.tokenizer.max_length == 48 and loaded.model.cameras == (PRIMARY, WRIST, EMPTY)


def test_bf16_load_keeps_the_suffix_projections_in_fp32(pi0_dir):
    model = load_pi0_checkpoint(pi0_dir, dtype=torch.bfloat16).model
    assert model.projector.weight.dtype == torch.bfloat16 and model.action_out_proj.weight.dtype == torch.float32
    images, tokens, mask, state, noise = query(load_pi0_checkpoint(pi0_dir, dtype=torch.float32))
    assert model.step(images, None, tokens, mask, state, noise).actions.dtype == torch.float32


def test_openpis_unprefixed_names_and_a_tied_embedding_saved_once_load(pi0_dir, tmp_path):
    path = copy(pi0_dir, tmp_path)
    tensors = load_file(str(path / "model.safetensors"))
    tensors = {k[len("model."):]: v for k, v in tensors.items()}
    tensors["paligemma_with_expert.paligemma.lm_head.weight"] = tensors.pop(
        "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight")
    save_file(tensors, str(path / "model.safetensors"))
    loaded = load_pi0_checkpoint(path, dtype=torch.float32)
    reference = load_pi0_checkpoint(pi0_dir, dtype=torch.float32)
    assert torch.equal(loaded.model.language.embed_tokens.weight, reference.model.language.embed_tokens.weight)


def test_the_real_config_has_spec_15s_sizes():
    config = Pi0Config.from_dict({
        "type": "pi0", "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "empty_cameras": 1,
        "input_features": {PRIMARY: {"type": "VISUAL", "shape": [3, 256, 256]},
                           WRIST: {"type": "VISUAL", "shape": [3, 256, 256]},
                           "observation.state": {"type": "STATE", "shape": [8]}},
        "output_features": {"action": {"type": "ACTION", "shape": [7]}},
    })
    assert config.image_keys == (PRIMARY, WRIST, EMPTY) and (config.state_dim, config.action_dim) == (8, 7)
    assert (config.chunk_size, config.max_state_dim, config.num_inference_steps, config.tokenizer_max_length) == (50, 32, 10, 48)
    with torch.device("meta"):
        shapes = {k: tuple(v.shape) for k, v in to_checkpoint(Pi0(config).state_dict()).items()}
    v, l, e = (p[len("model."):] for p in (V, L, E))
    assert shapes[v + "encoder.layers.26.mlp.fc1.weight"] == (4304, 1152)
    assert shapes[v + "encoder.layers.0.self_attn.k_proj.weight"] == (1152, 1152)
    assert shapes[l + "layers.17.self_attn.q_proj.weight"] == (2048, 2048)
    assert shapes[l + "layers.0.self_attn.k_proj.weight"] == (256, 2048)
    assert shapes[l + "layers.0.mlp.gate_proj.weight"] == (16384, 2048)
    assert shapes[l + "embed_tokens.weight"] == (257152, 2048)
    assert shapes[e + "layers.0.self_attn.q_proj.weight"] == (2048, 1024)
    assert shapes[e + "layers.0.self_attn.o_proj.weight"] == (1024, 2048)
    assert shapes[e + "layers.17.mlp.down_proj.weight"] == (1024, 4096)
    assert shapes["action_time_mlp_in.weight"] == (1024, 2048) and shapes["action_out_proj.weight"] == (32, 1024)
    total = sum(torch.Size(s).numel() for s in shapes.values())
    assert 3.2e9 < total < 3.4e9  # PaliGemma 3B's pieces plus the 300M expert, no lm_heads


@pytest.mark.parametrize("change, message", [
    (dict(type="pi05"), "STATE is 'MEAN_STD'; pi05 here reads QUANTILES"),  # pi0's file relabelled
    (dict(type="act"), "type 'act'; this loader reads LeRobot's 'pi0' and 'pi05' policies only"),
    (dict(dtype="float16"), "dtype 'float16' is unknown; accepted: bfloat16, float32"),
    (dict(paligemma_variant="gemma_7b"), "paligemma_variant 'gemma_7b' is unknown; accepted: gemma_2b, gemma_300m"),
    (dict(image_resolution=[224, 256]), "image_resolution must be a square"),
    (dict(chunk_size="50"), "chunk_size must be a positive integer"),
    (dict(normalization_mapping={"STATE": "QUANTILES"}), "STATE is 'QUANTILES'"),
    (dict(input_features={PRIMARY: {"type": "VISUAL", "shape": [224, 224]}}), r"VISUAL, so its shape must be \[3, H, W\]"),
    (dict(output_features={"action": {"type": "ACTION", "shape": [7, 2]}}), r"action must be a ACTION feature of shape \[n\]"),
])
def test_a_bad_config_is_refused_by_name(pi0_dir, tmp_path, change, message):
    path = copy(pi0_dir, tmp_path)
    config = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps({**config, **change}))
    with pytest.raises(CheckpointError, match=message):
        inspect_pi0_checkpoint(path)


def test_a_missing_or_misshaped_tensor_is_named_with_its_shapes(pi0_dir, tmp_path):
    path = copy(pi0_dir, tmp_path)
    tensors = load_file(str(path / "model.safetensors"))
    name = E + "layers.2.self_attn.v_proj.weight"
    save_file({k: v for k, v in tensors.items() if k != name}, str(path / "model.safetensors"))
    with pytest.raises(CheckpointError, match=rf"lacks 1 tensor.*{name}.*expected shape \(16, 32\)"):
        inspect_pi0_checkpoint(path)
    save_file({**tensors, name: torch.zeros(32, 32)}, str(path / "model.safetensors"))
    with pytest.raises(CheckpointError, match=rf"tensor {name} has shape \(32, 32\).*expects \(16, 32\)"):
        load_pi0_checkpoint(path)
    save_file({**tensors, "model.time_mlp_in.weight": torch.zeros(2, 2)}, str(path / "model.safetensors"))
    with pytest.raises(CheckpointError, match="holds pi0.5's weights .e.g. model.time_mlp_in.weight. but config.json says type 'pi0'"):
        inspect_pi0_checkpoint(path)


def test_missing_statistics_are_named(pi0_dir, tmp_path):
    path = copy(pi0_dir, tmp_path)
    (path / "policy_preprocessor_step_5_normalizer_processor.safetensors").unlink()
    with pytest.raises(CheckpointError, match="lacks the statistics file policy_preprocessor_step_5_normalizer_processor"):
        inspect_pi0_checkpoint(path)
    (path / "policy_postprocessor.json").unlink()
    shutil.copy(pi0_dir / "policy_preprocessor_step_5_normalizer_processor.safetensors", path)
    with pytest.raises(CheckpointError, match="has no policy_postprocessor.json"):
        load_pi0_checkpoint(path)
    shutil.copy(pi0_dir / "policy_postprocessor.json", path)
    save_file({"action.mean": torch.zeros(6), "action.std": torch.ones(6)},
              str(path / "policy_postprocessor_step_0_unnormalizer_processor.safetensors"))
    with pytest.raises(CheckpointError, match=r"action.mean in .* has shape \(6,\), the config's action has 7"):
        inspect_pi0_checkpoint(path)


def test_a_missing_tokenizer_says_where_to_put_paligemmas(pi0_dir, tmp_path):
    path = copy(pi0_dir, tmp_path)
    (path / "tokenizer.json").unlink()
    with pytest.raises(CheckpointError, match=r"has no tokenizer.json.*google/paligemma-3b-pt-224.*tokenizer=PATH"):
        load_pi0_checkpoint(path)
    with pytest.raises(CheckpointError, match="the tokenizer .*nowhere.json does not exist"):
        load_pi0_checkpoint(path, tokenizer=tmp_path / "nowhere.json")
    assert load_pi0_checkpoint(path, dtype=torch.float32, tokenizer=pi0_dir / "tokenizer.json").tokenizer.vocab_size == 1024


def test_which_directories_are_pi0s(pi0_dir, tmp_path, tiny_checkpoint_dir):
    assert is_pi0_checkpoint(pi0_dir) and not is_pi0_checkpoint(tiny_checkpoint_dir) and not is_pi0_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="does not exist"):
        inspect_pi0_checkpoint(tmp_path / "absent")
