"""benchmarks/gpu.py's checks, run on a tiny model on the CPU (the script itself runs on a GPU machine)."""

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def gpu(benchmark_script):
    return benchmark_script("gpu")


def test_the_gpu_benchmark_checks_hold_on_a_tiny_model(gpu):
    checkpoint = gpu.build("tiny", "cpu", torch.float32)
    assert next(checkpoint.model.parameters()).dtype == torch.float32
    frames = np.load(gpu.FRAMES)["frames"][:3]
    exact = gpu.exactness(checkpoint, frames[0], "cpu")
    assert exact["keyframe_bit_identical"] and exact["capture_leaves_logits_bit_identical"] and exact["captured_rows_sum_to_1"]
    assert exact["sdpa_vs_math_max_abs_logit_diff"] < 1e-3 * max(1.0, exact["logit_scale"])
    latency = gpu.latency(checkpoint, frames, ("off", "libero"))
    assert latency["off"]["ratio_to_off"] == 1.0 and latency["libero"]["fusion_rate"] > 0
    batched = gpu.throughput(checkpoint, frames, "libero", 2, "cpu")
    assert batched["streams"] == 2 and batched["queries_per_s"] > 0


def test_the_full_size_config_is_openvla_7b(gpu):
    config = gpu.config_for("7b")
    text = config.text
    assert (text.num_hidden_layers, text.hidden_size, text.intermediate_size, text.vocab_size) == (32, 4096, 11008, 32064)
    assert config.tower_overrides == ({}, {}) and config.timm_model_ids[0].startswith("vit_large_patch14_reg4_dinov2")
