import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from ttf_vla.models.openvla import CheckpointError, load_checkpoint
from ttf_vla.models.openvla.checkpoint import INDEX_FILE, to_checkpoint_key
from ttf_vla.models.openvla.tiny import build_model, small_config


def copy_of(src, tmp_path):
    dst = tmp_path / "ckpt"
    shutil.copytree(src, dst)
    return dst


def index_of(path):
    return json.loads((path / INDEX_FILE).read_text())["weight_map"]


def test_layout_is_the_real_one(tiny_checkpoint_dir):
    names = {p.name for p in tiny_checkpoint_dir.iterdir()}
    assert {"config.json", INDEX_FILE, "tokenizer.json", "tokenizer_config.json", "preprocessor_config.json", "dataset_statistics.json"} <= names
    shards = sorted(n for n in names if n.endswith(".safetensors"))
    assert len(shards) > 1 and shards[0] == f"model-00001-of-{len(shards):05d}.safetensors"
    weight_map = index_of(tiny_checkpoint_dir)
    assert "vision_backbone.featurizer.blocks.0.ls1.scale_factor" in weight_map
    assert not any(k.endswith(".gamma") for k in weight_map)
    assert "vision_backbone.fused_featurizer.attn_pool.q.weight" in weight_map
    preprocessor = json.loads((tiny_checkpoint_dir / "preprocessor_config.json").read_text())
    assert preprocessor["means"][0] == [0.484375, 0.455078125, 0.40625] and preprocessor["stds"][1] == [0.5, 0.5, 0.5]


def test_round_trip_is_bit_exact(tiny_checkpoint_dir, tiny_checkpoint):
    original = build_model(small_config("tiny"), seed=0).state_dict()
    loaded = tiny_checkpoint.model.state_dict()
    assert original.keys() == loaded.keys()
    assert all(torch.equal(original[k], loaded[k]) for k in original)
    assert all(v.device.type == "cpu" and v.dtype == torch.float32 for v in loaded.values())


def test_bf16_load_converts_every_tensor(tiny_checkpoint_dir):
    checkpoint = load_checkpoint(tiny_checkpoint_dir, dtype=torch.bfloat16)
    assert {p.dtype for p in checkpoint.model.parameters()} == {torch.bfloat16}
    assert not any(p.is_meta for p in checkpoint.model.parameters())


def test_missing_shard_is_named(tiny_checkpoint_dir, tmp_path):
    path = copy_of(tiny_checkpoint_dir, tmp_path)
    shard = sorted(set(index_of(path).values()))[-1]
    (path / shard).unlink()
    with pytest.raises(CheckpointError, match=f"missing shard file\\(s\\) {shard}"):
        load_checkpoint(path)


def test_missing_tensor_is_named(tiny_checkpoint_dir, tmp_path):
    path = copy_of(tiny_checkpoint_dir, tmp_path)
    weight_map = index_of(path)
    key = "language_model.model.layers.3.mlp.up_proj.weight"
    shard = path / weight_map[key]
    tensors = load_file(str(shard))
    del tensors[key]
    save_file(tensors, str(shard))
    with pytest.raises(CheckpointError, match="lacks 1 tensors .*up_proj"):
        load_checkpoint(path)
    del weight_map[key]
    (path / INDEX_FILE).write_text(json.dumps({"weight_map": weight_map}))
    with pytest.raises(CheckpointError, match="1 tensors missing .*layers.3.mlp.up_proj.weight"):
        load_checkpoint(path)


def test_shape_mismatch_is_named(tiny_checkpoint_dir, tmp_path):
    path = copy_of(tiny_checkpoint_dir, tmp_path)
    key = "projector.fc3.bias"
    shard = path / index_of(path)[key]
    tensors = load_file(str(shard))
    tensors[key] = torch.zeros(3)
    save_file(tensors, str(shard))
    with pytest.raises(CheckpointError, match=r"projector.fc3.bias has shape \(3,\).*expects \(64,\)"):
        load_checkpoint(path)


@pytest.mark.parametrize("name", ["config.json", "tokenizer.json", "preprocessor_config.json"])
def test_missing_files_are_named(tiny_checkpoint_dir, tmp_path, name):
    path = copy_of(tiny_checkpoint_dir, tmp_path)
    (path / name).unlink()
    with pytest.raises(CheckpointError, match=f"missing {name}"):
        load_checkpoint(path)


def test_missing_directory(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")


def test_statistics_fall_back_to_config_norm_stats(tiny_checkpoint_dir, tmp_path):
    path = copy_of(tiny_checkpoint_dir, tmp_path)
    (path / "dataset_statistics.json").unlink()
    assert "libero_object_no_noops" in load_checkpoint(path).norm_stats
    config = json.loads((path / "config.json").read_text())
    config["norm_stats"] = {}
    (path / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="no dataset_statistics.json"):
        load_checkpoint(path)


def test_single_file_checkpoints_load(tiny_checkpoint_dir, tmp_path):
    path = copy_of(tiny_checkpoint_dir, tmp_path)
    merged = {}
    for shard in sorted(set(index_of(path).values())):
        merged.update(load_file(str(path / shard)))
        (path / shard).unlink()
    (path / INDEX_FILE).unlink()
    save_file(merged, str(path / "model.safetensors"))
    assert load_checkpoint(path).model.projector.fc1.weight.shape == (4 * 80, 80)


def test_layerscale_is_stored_under_scale_factor():
    assert to_checkpoint_key("vision_backbone.featurizer.blocks.3.ls1.gamma") == "vision_backbone.featurizer.blocks.3.ls1.scale_factor"
    assert to_checkpoint_key("language_model.model.norm.weight") == "language_model.model.norm.weight"


def test_inspect_finds_the_same_faults_without_loading(tiny_checkpoint_dir, tmp_path):
    from ttf_vla.models.openvla import inspect_checkpoint

    assert inspect_checkpoint(tiny_checkpoint_dir).text.num_hidden_layers == 32
    path = copy_of(tiny_checkpoint_dir, tmp_path)
    key = "language_model.model.norm.weight"
    shard = path / index_of(path)[key]
    tensors = load_file(str(shard))
    tensors[key] = torch.zeros(5)
    save_file(tensors, str(shard))
    with pytest.raises(CheckpointError, match=r"language_model.model.norm.weight has shape \(5,\)"):
        inspect_checkpoint(path)


def test_the_checkpoint_attention_layer_round_trips_and_is_checked(tiny_checkpoint, tmp_path):
    from ttf_vla.models.openvla.config import ATTENTION_LAYER_KEY
    from ttf_vla.policies import OpenVLAPolicy

    from ttf_vla.models.openvla import OpenVLAConfig

    model = tiny_checkpoint.model
    original = model.config
    config = original.replace(ttf_attention_layer=3)
    assert OpenVLAConfig.from_hf_dict(config.to_hf_dict()).ttf_attention_layer == 3
    assert ATTENTION_LAYER_KEY not in model.config.to_hf_dict()  # absent for models that read the presets' layer
    with pytest.raises(ValueError, match="32-layer decoder"):
        model.config.replace(ttf_attention_layer=32)
    model.config = config
    try:
        assert OpenVLAPolicy(tiny_checkpoint, setting="libero").ttf_config.attention_layer == 3
        assert OpenVLAPolicy(tiny_checkpoint, setting="libero:layer=7").ttf_config.attention_layer == 7
    finally:
        model.config = original
