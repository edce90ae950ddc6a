"""Does K/V reuse hold on OpenVLA-OFT? How far it moves the chunk, in closed loop on LIBERO (docs/oft.md).

    MUJOCO_GL=egl .venv/bin/python benchmarks/oft_kv_reuse.py [--checkpoint OFT_DIR] [--tasks 0,4] [--inits 0,1]

TTF (`libero`, per camera) drives the robot. At every query the same fused tokens also run through the decoder
with the fused patches' rows skipped, their K/V from the cache (`models.oft.kv_reuse`), and the unfused tokens
through the full decoder (the baseline). Three chunks from one observation, in normalised units (what the L1
head regresses; the gripper in [0, 1]):

- reuse vs TTF: what K/V reuse adds to TTF (its own approximation);
- TTF vs off: what token fusion already changes, the scale the paper's method accepts;
- TTF vs its previous chunk: how much the chunk moves from query to query anyway.

Reported: medians and 90th percentiles of the per-query mean |difference| over the chunk's 8 x 6 arm values,
and the share of gripper commands on the other side of 0.5. K/V reuse holds if its difference stays well
inside TTF's own. The relevance comes from TTF's full decoder (a deployed reuse would take its own).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ttf_vla.models.defaults import checkpoint_arg
from ttf_vla.envs.libero import LiberoEnv
from ttf_vla.envs.tasks import max_steps
from ttf_vla.envs.preprocess import postprocess_action, preprocess_libero_frame
from ttf_vla.fusion import CameraFusion
from ttf_vla.models.oft import KVReuse, camera_names, load_oft_checkpoint, normalize_proprio, unnormalize_chunk
from ttf_vla.models.oft.adapter import OFTInputs
from ttf_vla.models.openvla.actions import resolve_unnorm_key
from ttf_vla.policies import setting_for


def three_chunks(model, pixel_values, ids, proprio, fusion: CameraFusion, reuse: KVReuse):
    """(off, ttf, reuse) normalised chunks [chunk, 7] of one query; TTF's state steps once."""
    adapter, inputs = model.ttf, OFTInputs(pixel_values, list(ids), proprio)
    features = adapter.vision_tokens(inputs)
    fused, steps = fusion.fuse(features, adapter.fusion_pixels(fusion.config, inputs, 0))
    length = ids.shape[1]
    plain, _ = adapter.decoder_rows(features, inputs, None)
    embeds, _ = adapter.decoder_rows(fused, inputs, None)
    off = model.decode_actions(plain, length)
    capture = adapter.attention_capture(fusion.config.attention_layer, inputs)
    ttf = model.decode_actions(embeds, length, capture)
    fusion.observe_attention(adapter.relevance(capture.probs, inputs, 0, fusion.config))
    cache, skipped = reuse.plan(model, steps, embeds.shape[1], embeds.dtype, embeds.device)
    rows, positions = adapter.decoder_rows(fused, inputs, skipped)
    reused = model.decode_actions(rows, length, None, cache, None if skipped is None else positions)
    return off[0].float().numpy(), ttf[0].float().numpy(), reused[0].float().numpy(), steps


def arm_gap(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a[:, :6] - b[:, :6]).mean())


def gripper_flips(a: np.ndarray, b: np.ndarray) -> float:
    return float(((a[:, 6] > 0.5) != (b[:, 6] > 0.5)).mean())


@torch.inference_mode()
def run_episode(checkpoint, suite: str, task: int, init: int, env: LiberoEnv) -> list[dict]:
    model = checkpoint.model
    key = resolve_unnorm_key(checkpoint.norm_stats, f"{suite}_no_noops")
    stats = checkpoint.norm_stats[key]
    setting = setting_for("libero", model.config.vla, camera_names(model.config.num_images))
    fusion, reuse = CameraFusion(setting.ttf, camera_names(model.config.num_images)), KVReuse()
    ids = torch.tensor([checkpoint.tokenizer.prompt_ids(env.instruction)])
    obs, queries, previous, done, step = env.reset(init), [], None, False, 0
    while step < max_steps(suite) and not done:
        images = [preprocess_libero_frame(env.frame(obs), center_crop=True),
                  preprocess_libero_frame(env.wrist_frame(obs), center_crop=True)]
        pixel_values = torch.cat([checkpoint.processor(i).pixel_values for i in images], dim=1).to(model.dtype)
        proprio = torch.from_numpy(normalize_proprio(env.proprio(obs), stats)).to(model.dtype)[None]
        off, ttf, reused, steps = three_chunks(model, pixel_values, ids, proprio, fusion, reuse)
        keyframe = all(s.is_keyframe for s in steps.values())
        queries.append({"task": task, "init": init, "query": len(queries), "keyframe": keyframe, "skipped_rows": reuse.skipped,
                        "reuse_vs_ttf": arm_gap(reused, ttf), "ttf_vs_off": arm_gap(ttf, off),
                        "ttf_vs_previous": None if previous is None else arm_gap(ttf, previous),
                        "gripper_reuse_vs_ttf": gripper_flips(reused, ttf), "gripper_ttf_vs_off": gripper_flips(ttf, off)})
        previous = ttf
        for action in unnormalize_chunk(ttf, stats):
            obs, done = env.step(postprocess_action(action))
            step += 1
            if done or step >= max_steps(suite):
                break
    for q in queries:
        q["success"] = bool(done)
    return queries


def summary(lines: list[dict]) -> dict:
    fused = [q for q in lines if not q["keyframe"]]  # a keyframe reuses nothing: all three agree but off

    def spread(field: str, rows: list[dict]) -> dict:
        values = sorted(q[field] for q in rows if q[field] is not None)
        return {"median": round(statistics.median(values), 5), "p90": round(values[int(0.9 * (len(values) - 1))], 5)} if values else {}

    return {"queries": len(lines), "non_keyframe_queries": len(fused),
            "episodes": len({(q["task"], q["init"]) for q in lines}),
            "successes": len({(q["task"], q["init"]) for q in lines if q["success"]}),
            "skipped_rows_median": statistics.median(q["skipped_rows"] for q in fused) if fused else 0,
            **{field: spread(field, fused) for field in ("reuse_vs_ttf", "ttf_vs_off", "ttf_vs_previous")},
            "gripper_reuse_vs_ttf": round(float(np.mean([q["gripper_reuse_vs_ttf"] for q in fused])), 4) if fused else None,
            "gripper_ttf_vs_off": round(float(np.mean([q["gripper_ttf_vs_off"] for q in fused])), 4) if fused else None}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="oft-object-small", type=checkpoint_arg,
                        help="an OpenVLA-OFT checkpoint folder (default: the embedded oft-object-small)")
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--tasks", default="0", help="comma-separated task indices")
    parser.add_argument("--inits", default="0", help="comma-separated initial-state indices")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default="benchmarks/data/oft_kv_reuse.json")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(args.threads)
    checkpoint = load_oft_checkpoint(args.checkpoint, dtype=torch.float32)
    start, lines = time.monotonic(), []
    for task in (int(t) for t in args.tasks.split(",")):
        env = LiberoEnv(args.suite, task, wrist=True)
        try:
            for init in (int(i) for i in args.inits.split(",")):
                lines += run_episode(checkpoint, args.suite, task, init, env)
                print(f"task {task} init {init}: {len(lines)} queries so far, {time.monotonic() - start:.0f} s", file=sys.stderr)
        finally:
            env.close()
    result = {"checkpoint": str(args.checkpoint), "suite": args.suite, "summary": summary(lines), "queries": lines}
    print(json.dumps(result["summary"], indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"{time.monotonic() - start:.0f} s; wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
