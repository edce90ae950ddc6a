"""OpenVLA-7B on one GPU, random weights: step latency per setting, batched throughput, memory, exactness.

    python benchmarks/gpu.py                                   # on a CUDA machine: the full 7B architecture, bf16
    python benchmarks/gpu.py --size tiny --device cpu --steps 4 --streams 1,2    # the same checks, small, on a CPU

The model is OpenVLA-7B's architecture (DINOv2 ViT-L/14 + SigLIP so400m/14 towers, the fused projector,
Llama-2 7B with 32 layers) built on the device with random weights, so nothing is downloaded. Frames are the
recorded LIBERO sequence of `benchmarks/data/` (the acceleration benchmark's). Reported, in one run:

1. step latency (p50 / p99 over the steps after step 0) of `off`, `libero`, `vla-cache`, `ttf-kqv` and
   `ttf-kqv:towers=1` at batch 1, settings interleaved frame by frame, and each one's ratio to `off`;
2. batched throughput (queries/s) of `off` and `libero` with 1, 4 and 8 streams through `act_batch`;
3. peak GPU memory of the model and of the largest batch;
4. keyframe exactness: TTF's first step (a keyframe) gives bit-identical logits to the baseline;
5. capture parity: capturing the attention layer leaves the logits bit-identical, and the SDPA kernels'
   logits agree with the math (eager) kernel's within bf16 tolerance.
Written to be done in well under 8 minutes on one H100.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ttf_vla.latency import tail_latency
from ttf_vla.models.openvla.checkpoint import Checkpoint
from ttf_vla.models.openvla.config import OpenVLAConfig
from ttf_vla.models.openvla.llama import AttentionCapture, generate_greedy
from ttf_vla.models.openvla.model import OpenVLA
from ttf_vla.models.openvla.processor import ImageProcessor
from ttf_vla.models.openvla.tiny import example_norm_stats, small_config
from ttf_vla.models.openvla.tiny_tokenizer import tiny_prompt_tokenizer
from ttf_vla.policy import OpenVLAPolicy, act_batch

FRAMES = Path(__file__).parent / "data" / "libero_object_t0_frames.npz"
SETTINGS = ("off", "libero", "vla-cache", "ttf-kqv", "ttf-kqv:towers=1")
INSTRUCTION = "pick up the alphabet soup and place it in the basket"
KEY = "libero_object_no_noops"


def config_for(size: str) -> OpenVLAConfig:
    """OpenVLA-7B's architecture (the real towers, Llama-2 7B), or one of the small sizes."""
    return OpenVLAConfig(norm_stats=example_norm_stats()) if size == "7b" else small_config(size)


def build(size: str, device: str, dtype: torch.dtype) -> Checkpoint:
    config = config_for(size)
    previous = torch.get_default_dtype()
    torch.manual_seed(0)
    torch.set_default_dtype(dtype)  # built in its dtype on the device: 15 GB, never a 30 GB fp32 copy
    try:
        with torch.device(device):
            model = OpenVLA(config).eval().requires_grad_(False)
    finally:
        torch.set_default_dtype(previous)
    return Checkpoint(model, ImageProcessor(), tiny_prompt_tokenizer(), config.norm_stats, path=None)


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def latency(checkpoint: Checkpoint, frames: np.ndarray, settings) -> dict:
    policies = {s: OpenVLAPolicy(checkpoint, s) for s in settings}
    times = {s: [] for s in settings}
    for i, frame in enumerate(frames):
        order = list(settings[i % len(settings):]) + list(settings[: i % len(settings)])
        for s in order:
            policies[s].act(frame, INSTRUCTION, KEY)  # returns numpy: the step has finished on the device
            if i:  # step 0 is a full step in every setting
                times[s].append(policies[s].last.ms)
    base = np.median(times["off"])
    return {s: {**tail_latency(times[s]), "ratio_to_off": round(base / np.median(times[s]), 3),
                "fusion_rate": round(policies[s].stats.fusion_rate, 3)} for s in settings}


def throughput(checkpoint: Checkpoint, frames: np.ndarray, setting: str, streams: int, device: str) -> dict:
    policies = [OpenVLAPolicy(checkpoint, setting) for _ in range(streams)]
    times = []
    for i in range(len(frames)):
        images = [frames[(i + k) % len(frames)] for k in range(streams)]
        sync(device)
        start = time.perf_counter()
        act_batch(policies, images, [INSTRUCTION] * streams, [KEY] * streams)
        times.append(time.perf_counter() - start)
    step_s = float(np.median(times[1:] or times))
    return {"setting": setting, "streams": streams, "batch_ms": round(step_s * 1e3, 2), "queries_per_s": round(streams / step_s, 2)}


def exactness(checkpoint: Checkpoint, frame: np.ndarray, device: str) -> dict:
    base, ttf = OpenVLAPolicy(checkpoint, "off"), OpenVLAPolicy(checkpoint, "libero")
    base.act(frame, INSTRUCTION, KEY)
    ttf.act(frame, INSTRUCTION, KEY)
    keyframe = bool(torch.equal(base.last.first_logits, ttf.last.first_logits)) and base.last.token_ids == ttf.last.token_ids
    model = checkpoint.model
    processed = checkpoint.processor(frame)
    ids = torch.tensor([checkpoint.tokenizer.prompt_ids(INSTRUCTION)], device=device)
    with torch.inference_mode():
        pixels = processed.pixel_values.to(device, model.dtype)
        features = model.vision_backbone(pixels)
        patches = model.projector(torch.cat([features["dino"], features["siglip"]], dim=-1))
        embeds = model.embed_sequence(ids, patches)
        lm = model.language_model
        _, plain = generate_greedy(lm, embeds, 1)
        capture = AttentionCapture(layer=min(15, lm.config.num_hidden_layers - 1), query_start=1 + model.num_patches)
        _, captured = generate_greedy(lm, embeds, 1, capture=capture)
        from torch.nn.attention import SDPBackend, sdpa_kernel

        with sdpa_kernel(SDPBackend.MATH):
            _, eager = generate_greedy(lm, embeds, 1)
    probs = capture.probs
    return {
        "keyframe_bit_identical": keyframe,
        "capture_leaves_logits_bit_identical": bool(torch.equal(plain, captured)),
        "captured_rows_sum_to_1": bool(torch.allclose(probs.sum(-1), torch.ones_like(probs.sum(-1)), atol=1e-4)),
        "sdpa_vs_math_max_abs_logit_diff": float((plain - eager).abs().max()),
        "logit_scale": float(plain.abs().max()),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="7b", help="7b (OpenVLA-7B's architecture) or a small size: tiny, mid")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    parser.add_argument("--steps", type=int, default=13, help="frames per setting (step 0 is left out of the latency)")
    parser.add_argument("--streams", default="1,4,8")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("no CUDA device here: run on a GPU machine, or pass --device cpu --size tiny", file=sys.stderr)
        return 2
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float32
    frames = np.load(FRAMES)["frames"][: args.steps]
    began = time.perf_counter()
    checkpoint = build(args.size, args.device, dtype)
    sync(args.device)
    report = {"size": args.size, "device": args.device, "dtype": args.dtype, "build_s": round(time.perf_counter() - began, 1),
              "params_B": round(sum(p.numel() for p in checkpoint.model.parameters()) / 1e9, 3)}
    if args.device.startswith("cuda"):
        report["device_name"] = torch.cuda.get_device_name()
        report["model_memory_GB"] = round(torch.cuda.memory_allocated() / 1e9, 2)
        torch.cuda.reset_peak_memory_stats()
    report["exactness"] = exactness(checkpoint, frames[0], args.device)
    report["latency_ms"] = latency(checkpoint, frames, SETTINGS)
    report["throughput"] = [throughput(checkpoint, frames, s, int(n), args.device) for s in ("off", "libero") for n in args.streams.split(",")]
    if args.device.startswith("cuda"):
        report["peak_memory_GB"] = round(torch.cuda.max_memory_allocated() / 1e9, 2)
    report["total_s"] = round(time.perf_counter() - began, 1)
    print(json.dumps(report, indent=2))
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
