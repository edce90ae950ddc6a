"""OpenVLA-7B, OpenVLA-OFT-7B and pi0 (3B) on one GPU, random weights: latency per setting, batched throughput,
memory, exactness; every figure in one JSON file.

    python benchmarks/gpu.py --json gpu.json                     # on a CUDA machine: every family, real sizes, bf16
    python benchmarks/gpu.py --family oft --json oft.json        # one family
    python benchmarks/gpu.py --size tiny --device cpu --steps 3 --streams 1,2 --json /tmp/gpu.json   # the same flow, small

Each family's real architecture (`--size 7b`) is built directly on the device in bf16 with random weights
(`build`), so nothing is downloaded: OpenVLA-7B (DINOv2 ViT-L/14 + SigLIP so400m/14 towers, the fused projector,
Llama-2 7B with 32 layers), OpenVLA-OFT-7B (the same VLA read bidirectionally, two cameras, the proprio projector
and the L1 regression action head of SPEC 13), and pi0 (SigLIP So400m/14, Gemma 2B, the 300M action expert of
SPEC 15; its suffix projections in fp32, as the checkpoint loader keeps them). Frames are the recorded LIBERO sequence of `benchmarks/data/` (the acceleration
benchmark's); OFT's wrist camera sees them flipped and shifted further at every step (the hand moves), and a
slowly moving proprio. Every time is a policy's own step time, read after the device finished (`ttf_vla.measure.timing`).

Per family (`families.<name>` in the JSON):
- OpenVLA: step latency (p50 / p90 / p99 / max over the steps after step 0) of `off`, `libero`, `vla-cache`,
  `ttf-kqv`, `ttf-kqv:towers=1` at batch 1, settings interleaved frame by frame, each one's speed ratio to `off`
  and fusion rate; batched throughput (queries/s) of `off` and `libero` with 1, 4 and 8 streams (`act_batch`);
  keyframe exactness (TTF's first step gives bit-identical logits to the baseline's) and capture parity.
- OpenVLA-OFT: chunk latency of `off` and `libero` (both cameras fused) at batch 1, with ms per action (a chunk
  is 8 actions); batched chunks with 1, 4 and 8 streams (`act_chunk_batch`: the towers batched, the decoder once
  per prompt length); keyframe exactness (TTF's first chunk equals the baseline's bit for bit).
- pi0: query latency of `off`, `libero` and `ttf-kqv` at batch 1 (SigLIP on both cameras, the prefix, the 10
  Euler steps), settings interleaved, with the prefix rows ttf-kqv ran and its chunk's distance from `libero`'s;
  batched queries of `off` and `libero` with 1, 4 and 8 streams (`Pi0Policy.infer_batch`; ttf-kqv runs alone);
  keyframe exactness (the first chunk of `libero` and of `ttf-kqv` equals `off`'s bit for bit).
- Every family: build time, parameter count, model memory and peak memory (`torch.cuda.max_memory_allocated` over the
  family's whole run, its largest batch included).
docs/acceleration.md ("On a GPU") says what each figure means. Written to finish in well under 8 minutes on one H100.
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from ttf_vla.measure.latency import tail_latency
from ttf_vla.models.openvla.checkpoint import Checkpoint
from ttf_vla.models.openvla.config import OpenVLAConfig
from ttf_vla.models.openvla.llama import AttentionCapture, generate_greedy
from ttf_vla.models.openvla.model import OpenVLA
from ttf_vla.models.openvla.processor import ImageProcessor
from ttf_vla.models.openvla.tiny import example_norm_stats, small_config
from ttf_vla.models.openvla.tiny_tokenizer import tiny_prompt_tokenizer
from ttf_vla.models.oft import OFTCheckpoint, OFTConfig, OpenVLAOFT
from ttf_vla.models.oft.tiny import example_oft_norm_stats
from ttf_vla.models.pi0 import Pi0, Pi0Checkpoint, Pi0Config, pi0_config, tiny_pi0_tokenizer
from ttf_vla.models.pi0.model import SUFFIX_MODULES
from ttf_vla.models.pi0.tiny import example_stats
from ttf_vla.policies import Observation, OFTPolicy, Pi0Policy, act_chunk_batch
from ttf_vla.policies import OpenVLAPolicy, act_batch
from ttf_vla.measure.timing import synchronize

FRAMES = Path(__file__).parent / "data" / "libero_object_t0_frames.npz"
FAMILIES = ("openvla", "oft", "pi0")
SETTINGS = ("off", "libero", "vla-cache", "ttf-kqv", "ttf-kqv:towers=1")
OFT_SETTINGS = ("off", "libero")  # OFT runs off and the TTF presets (no decoder K/V reuse: docs/oft.md)
THROUGHPUT_SETTINGS = ("off", "libero")
PI0_SETTINGS = ("off", "libero", "ttf-kqv")  # ttf-kqv keeps a prefix cache per stream: latency only, never batched
INSTRUCTION = "pick up the alphabet soup and place it in the basket"
KEY = "libero_object_no_noops"


def config_for(size: str) -> OpenVLAConfig:
    """OpenVLA-7B's architecture (the real towers, Llama-2 7B), or one of the small sizes."""
    return OpenVLAConfig(norm_stats=example_norm_stats()) if size == "7b" else small_config(size)


def oft_config_for(size: str) -> OFTConfig:
    """OpenVLA-OFT-7B's: that VLA, two cameras, the proprio projector and the action head (LIBERO constants)."""
    return OFTConfig(vla=config_for(size).replace(norm_stats=example_oft_norm_stats()))


def pi0_config_for(size: str) -> Pi0Config:
    """pi0's real architecture (SigLIP So400m/14, Gemma 2B, the 300M expert, PaliGemma's vocabulary) for `7b` (the
    real sizes), or one of the small sizes."""
    return Pi0Config() if size == "7b" else pi0_config(size)


def build(size: str, device: str, dtype: torch.dtype, family: str = "openvla") -> Checkpoint | OFTCheckpoint | Pi0Checkpoint:
    """The family's model of `size`, random weights, built directly on `device` in `dtype` (the GPU run's path:
    a 7B model is 15 GB in bf16, never a 30 GB fp32 copy first)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; accepted: {', '.join(FAMILIES)}")
    config = {"openvla": config_for, "oft": oft_config_for, "pi0": pi0_config_for}[family](size)
    previous = torch.get_default_dtype()
    torch.manual_seed(0)
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            model = {"openvla": OpenVLA, "oft": OpenVLAOFT, "pi0": Pi0}[family](config).eval().requires_grad_(False)
    finally:
        torch.set_default_dtype(previous)
    if family == "pi0":
        for name in SUFFIX_MODULES:  # as `load_pi0_checkpoint`: the suffix projections stay fp32
            getattr(model, name).float()
        return Pi0Checkpoint(model, tiny_pi0_tokenizer(config.tokenizer_max_length), example_stats(config), path=None)
    if family == "openvla":
        return Checkpoint(model, ImageProcessor(), tiny_prompt_tokenizer(), config.norm_stats, path=None)
    return OFTCheckpoint(model, ImageProcessor(), tiny_prompt_tokenizer(), config.vla.norm_stats, path=None)


def rotated(settings, i: int) -> list:
    """The settings in turn, starting one further at every frame: machine noise hits them alike."""
    return list(settings[i % len(settings):]) + list(settings[: i % len(settings)])


# ----------------------------------------------------------------------------------------------- OpenVLA


def latency(checkpoint: Checkpoint, frames: np.ndarray, settings) -> dict:
    policies = {s: OpenVLAPolicy(checkpoint, s) for s in settings}
    times = {s: [] for s in settings}
    for i, frame in enumerate(frames):
        for s in rotated(settings, i):
            policies[s].act(frame, INSTRUCTION, KEY)
            if i:  # step 0 is a full step in every setting (and the kernels' warm-up)
                times[s].append(policies[s].last.ms)
    base = np.median(times["off"])
    return {s: {**tail_latency(times[s]), "ratio_to_off": round(float(base / np.median(times[s])), 3),
                "fusion_rate": round(policies[s].stats.fusion_rate, 3)} for s in settings}


def throughput(checkpoint: Checkpoint, frames: np.ndarray, setting: str, streams: int) -> dict:
    policies = [OpenVLAPolicy(checkpoint, setting) for _ in range(streams)]
    times = []
    for i in range(len(frames)):
        images = [frames[(i + k) % len(frames)] for k in range(streams)]
        act_batch(policies, images, [INSTRUCTION] * streams, [KEY] * streams)
        times.append(policies[0].last.ms)  # the batch's time
    step_ms = float(np.median(times[1:] or times))
    return {"setting": setting, "streams": streams, "batch_ms": round(step_ms, 2), "queries_per_s": round(streams / step_ms * 1e3, 2)}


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


def run_openvla(checkpoint: Checkpoint, frames: np.ndarray, streams: list[int]) -> dict:
    return {
        "exactness": exactness(checkpoint, frames[0], str(checkpoint.model.device)),
        "latency_ms": latency(checkpoint, frames, SETTINGS),
        "throughput": [throughput(checkpoint, frames, s, n) for s in THROUGHPUT_SETTINGS for n in streams],
    }


# ----------------------------------------------------------------------------------------------- OpenVLA-OFT


def wrist_frames(frames: np.ndarray) -> np.ndarray:
    """The hand's view: the scene flipped and shifted further at every step, so every patch changes."""
    return np.stack([np.roll(frame[::-1], shift=5 * t, axis=1) for t, frame in enumerate(frames)])


def proprio_at(step: int) -> np.ndarray:
    """Raw 8-d proprio (eef position, axis-angle, finger joints) inside the example statistics' bounds, moving a little."""
    return np.array([-0.02, 0.0, 1.05, 3.0, -0.1, 0.0, 0.02, -0.02]) + 0.002 * step


def oft_query(frames: np.ndarray, wrist: np.ndarray, i: int) -> tuple:
    return frames[i % len(frames)], wrist[i % len(frames)], proprio_at(i % len(frames)), INSTRUCTION, KEY


def oft_latency(checkpoint: OFTCheckpoint, frames: np.ndarray, settings) -> dict:
    policies = {s: OFTPolicy(checkpoint, s) for s in settings}
    wrist = wrist_frames(frames)
    times = {s: [] for s in settings}
    for i in range(len(frames)):
        for s in rotated(settings, i):
            policies[s].act_chunk(*oft_query(frames, wrist, i))
            if i:
                times[s].append(policies[s].last.ms)
    base, chunk = np.median(times["off"]), checkpoint.model.config.chunk
    out = {}
    for s in settings:
        fusion = policies[s].fusion
        out[s] = {**tail_latency(times[s]), "ms_per_action": round(float(np.median(times[s])) / chunk, 3),
                  "ratio_to_off": round(float(base / np.median(times[s])), 3),
                  "fusion_rate": round(policies[s].stats.fusion_rate, 3),
                  "fusion_rate_per_camera": {} if fusion is None else
                  {c: round(v.fusion_rate, 3) for c, v in fusion.stats_per_camera.items()}}
    return out


def oft_throughput(checkpoint: OFTCheckpoint, frames: np.ndarray, setting: str, streams: int) -> dict:
    policies = [OFTPolicy(checkpoint, setting) for _ in range(streams)]
    wrist = wrist_frames(frames)
    times = []
    for i in range(len(frames)):
        queries = [oft_query(frames, wrist, i + k) for k in range(streams)]
        act_chunk_batch(policies, *(list(column) for column in zip(*queries)))
        times.append(policies[0].last.ms)  # the batch's time
    step_ms = float(np.median(times[1:] or times))
    chunks_per_s = streams / step_ms * 1e3
    return {"setting": setting, "streams": streams, "batch_ms": round(step_ms, 2), "chunks_per_s": round(chunks_per_s, 2),
            "actions_per_s": round(chunks_per_s * checkpoint.model.config.chunk, 1)}


def oft_exactness(checkpoint: OFTCheckpoint, frames: np.ndarray) -> dict:
    wrist = wrist_frames(frames)
    base, ttf = OFTPolicy(checkpoint, "off"), OFTPolicy(checkpoint, "libero")
    chunk = base.act_chunk(*oft_query(frames, wrist, 0))
    fused = ttf.act_chunk(*oft_query(frames, wrist, 0))
    return {"keyframe_bit_identical": bool(ttf.last.is_keyframe and np.array_equal(chunk, fused)),
            "chunk_finite": bool(np.isfinite(chunk).all()), "chunk_shape": list(chunk.shape)}


def run_oft(checkpoint: OFTCheckpoint, frames: np.ndarray, streams: list[int]) -> dict:
    return {
        "exactness": oft_exactness(checkpoint, frames),
        "latency_ms": oft_latency(checkpoint, frames, OFT_SETTINGS),
        "throughput": [oft_throughput(checkpoint, frames, s, n) for s in THROUGHPUT_SETTINGS for n in streams],
    }


# ----------------------------------------------------------------------------------------------- pi0


def pi0_observation(frames: np.ndarray, wrist: np.ndarray, i: int) -> Observation:
    return Observation({"primary": frames[i % len(frames)], "wrist": wrist[i % len(frames)]}, INSTRUCTION,
                       proprio_at(i % len(frames)))


def pi0_latency(checkpoint: Pi0Checkpoint, frames: np.ndarray, settings) -> dict:
    policies = {s: Pi0Policy(checkpoint, s) for s in settings}  # one seed: every setting draws the same noise
    wrist = wrist_frames(frames)
    times = {s: [] for s in settings}
    rows, gaps = [], []
    std = checkpoint.stats["action"]["std"]
    for i in range(len(frames)):
        chunks = {}
        for s in rotated(settings, i):
            chunks[s] = policies[s].infer(pi0_observation(frames, wrist, i))
            if i:
                times[s].append(policies[s].last.ms)
        kqv = policies.get("ttf-kqv")
        if kqv is not None and "libero" in chunks and not kqv.last.is_keyframe:
            rows.append(kqv.last.prefill_rows)
            gaps.append(float(np.abs((chunks["ttf-kqv"] - chunks["libero"]) / std).mean()))  # normalised units
    base = np.median(times["off"])
    out = {}
    for s in settings:
        fusion = policies[s].fusion
        names = {key: camera for camera, key in policies[s].keys.items()}
        out[s] = {**tail_latency(times[s]), "ratio_to_off": round(float(base / np.median(times[s])), 3),
                  "fusion_rate": round(policies[s].stats.fusion_rate, 3),
                  "fusion_rate_per_camera": {} if fusion is None else
                  {names[c]: round(v.fusion_rate, 3) for c, v in fusion.stats_per_camera.items()}}
    if "ttf-kqv" in out:
        out["ttf-kqv"].update(prefill_rows_median=float(np.median(rows)) if rows else None,
                              prefix_rows=checkpoint.model.config.prefix_length,
                              chunk_vs_libero_mean_abs_median=round(float(np.median(gaps)), 5) if gaps else None)
    return out


def pi0_throughput(checkpoint: Pi0Checkpoint, frames: np.ndarray, setting: str, streams: int) -> dict:
    policies = [Pi0Policy(checkpoint, setting, seed=k) for k in range(streams)]
    wrist = wrist_frames(frames)
    times = []
    for i in range(len(frames)):
        Pi0Policy.infer_batch(policies, [pi0_observation(frames, wrist, i + k) for k in range(streams)])
        times.append(policies[0].last.ms)  # the batch's time
    step_ms = float(np.median(times[1:] or times))
    chunks_per_s = streams / step_ms * 1e3
    return {"setting": setting, "streams": streams, "batch_ms": round(step_ms, 2), "chunks_per_s": round(chunks_per_s, 2),
            "executed_actions_per_s": round(chunks_per_s * policies[0].execute, 1)}


def pi0_exactness(checkpoint: Pi0Checkpoint, frames: np.ndarray) -> dict:
    wrist = wrist_frames(frames)
    chunks = {s: Pi0Policy(checkpoint, s).infer(pi0_observation(frames, wrist, 0)) for s in PI0_SETTINGS}
    return {"keyframe_bit_identical": {s: bool(np.array_equal(chunks[s], chunks["off"])) for s in PI0_SETTINGS if s != "off"},
            "chunk_finite": bool(np.isfinite(chunks["off"]).all()), "chunk_shape": list(chunks["off"].shape)}


def run_pi0(checkpoint: Pi0Checkpoint, frames: np.ndarray, streams: list[int]) -> dict:
    return {
        "exactness": pi0_exactness(checkpoint, frames),
        "latency_ms": pi0_latency(checkpoint, frames, PI0_SETTINGS),
        "throughput": [pi0_throughput(checkpoint, frames, s, n) for s in THROUGHPUT_SETTINGS for n in streams],
    }


# ----------------------------------------------------------------------------------------------- the run

RUNS = {"openvla": run_openvla, "oft": run_oft, "pi0": run_pi0}


def run_family(family: str, args, dtype: torch.dtype, frames: np.ndarray, streams: list[int]) -> dict:
    cuda = args.device.startswith("cuda")
    began = time.perf_counter()
    if cuda:
        torch.cuda.reset_peak_memory_stats(args.device)
    checkpoint = build(args.size, args.device, dtype, family)
    synchronize(args.device)
    section = {"build_s": round(time.perf_counter() - began, 1),
               "params_B": round(sum(p.numel() for p in checkpoint.model.parameters()) / 1e9, 3)}
    if cuda:
        section["model_memory_GB"] = round(torch.cuda.memory_allocated(args.device) / 1e9, 2)
    section.update(RUNS[family](checkpoint, frames, streams))
    if cuda:
        section["peak_memory_GB"] = round(torch.cuda.max_memory_allocated(args.device) / 1e9, 2)
    section["total_s"] = round(time.perf_counter() - began, 1)
    del checkpoint
    gc.collect()
    if cuda:
        torch.cuda.empty_cache()  # the next family starts from an empty device
    return section


def environment(device: str) -> dict:
    cuda = device.startswith("cuda")
    return {
        "device": device,
        "device_name": torch.cuda.get_device_name(device) if cuda else (platform.processor() or platform.machine()),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,  # the CUDA torch was built with
        "cudnn": torch.backends.cudnn.version() if cuda else None,
        "python": platform.python_version(),
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()), formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="families: openvla = OpenVLA-7B (step latency of " + ", ".join(SETTINGS) +
                                            "; act_batch throughput); oft = OpenVLA-OFT-7B (chunk latency of " +
                                            ", ".join(OFT_SETTINGS) + ", both cameras; act_chunk_batch throughput); pi0 = "
                                            "pi0 3B (query latency of " + ", ".join(PI0_SETTINGS) + "; infer_batch throughput)")
    parser.add_argument("--family", default="all", choices=("all", *FAMILIES),
                        help="which family to measure: openvla (OpenVLA-7B), oft (OpenVLA-OFT-7B), pi0 (pi0 3B), or all "
                             "(default)")
    parser.add_argument("--size", default="7b", help="7b (the real architectures: pi0's is 3B) or a small size: tiny, mid")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtype", default="bf16", choices=["bf16", "fp32"])
    parser.add_argument("--steps", type=int, default=13, help="frames per setting (step 0 is left out of the latency)")
    parser.add_argument("--streams", default="1,4,8", help="batch sizes of the throughput runs")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--json", type=Path, default=Path("gpu.json"), help="the report (default gpu.json), written after each family")
    args = parser.parse_args(argv)
    if args.steps < 2:
        parser.error("--steps must be at least 2: step 0 is left out of the latency")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("no CUDA device here: run on a GPU machine, or pass --device cpu --size tiny", file=sys.stderr)
        return 2
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float32
    frames = np.load(FRAMES)["frames"][: args.steps]
    streams = [int(n) for n in args.streams.split(",")]
    began = time.perf_counter()
    report = {**environment(args.device), "size": args.size, "dtype": args.dtype, "steps": len(frames), "streams": streams,
              "families": {}}
    failed = False
    for family in FAMILIES if args.family == "all" else (args.family,):
        try:
            report["families"][family] = run_family(family, args, dtype, frames, streams)
        except Exception as error:  # keep what the other families measured, and say what failed
            traceback.print_exc()
            report["families"][family] = {"error": f"{type(error).__name__}: {error}"}
            failed = True
        report["total_s"] = round(time.perf_counter() - began, 1)
        args.json.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
