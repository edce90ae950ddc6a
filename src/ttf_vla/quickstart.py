"""README command 1: baseline vs TTF with the embedded model, first frame by frame on a generated scene
with a moving object (what TTF reuses, what it costs, keyframes equal to the baseline), then on a real
LIBERO closed-loop episode pair (success, fusion rate, mask videos).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .settings import parse_setting
from .models.openvla import load_checkpoint
from .policies import OpenVLAPolicy
from .evaluation.mask_pictures import mask_grid, overlay_masks, save_png

DEMO_INSTRUCTION = "pick up the alphabet soup and place it in the basket"
DEMO_UNNORM_KEY = "libero_object_no_noops"


def moving_object_frames(num_frames: int = 12, size: int = 224, seed: int = 0) -> np.ndarray:
    """[T, size, size, 3] uint8: a static textured table with a red block sliding across it and a small
    blue block that moves once, halfway through."""
    rng = np.random.default_rng(seed)
    cells = rng.integers(90, 200, size=(8, 8, 3)).astype(np.uint8)
    background = np.kron(cells, np.ones((size // 8, size // 8, 1), dtype=np.uint8))
    background = (background.astype(np.int16) + rng.integers(-6, 7, size=background.shape)).clip(0, 255).astype(np.uint8)
    frames = []
    for t in range(num_frames):
        frame = background.copy()
        x = int(20 + t * (size - 80) / max(1, num_frames - 1))
        frame[90:140, x : x + 40] = (210, 40, 40)
        y = 30 if t < num_frames // 2 else 60
        frame[y : y + 24, 160:184] = (40, 60, 200)
        frames.append(frame)
    return np.stack(frames)


@dataclass
class DemoResult:
    rows: list[dict]
    picture: Path
    passes: int


KQV = "ttf-kqv"  # the speed story: TTF's masks, and the fused tokens' K/V reused instead of recomputed


def run_demo(
    out_dir: str | Path = "out/demo", num_frames: int = 12, ttf: str = "libero", seed: int = 0, checkpoint: str | Path | None = None,
    passes: int = 3,
) -> DemoResult:
    """The baseline, `ttf` and ttf-kqv on the same frames, `passes` times over, interleaved frame by frame.

    A step's time is the least of its passes (what the step costs when nothing else holds the cores), and a
    setting's ms/step the median of those over the frames after the first; its FLOPs are measured, so load
    cannot move them. Every pass must give the same actions, or the demo stops (nondeterminism is a bug)."""
    from .models.defaults import default_checkpoint

    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    if num_frames < 2:
        raise ValueError(f"the demo needs at least 2 frames (one keyframe, then fusion), got {num_frames}")
    torch.manual_seed(seed)
    out_dir = Path(out_dir)
    loaded = load_checkpoint(checkpoint or default_checkpoint(), dtype=torch.float32)
    frames = moving_object_frames(num_frames, seed=seed)

    setting = parse_setting(ttf)  # a bad label fails here, before any step
    if setting.ttf is None:
        raise ValueError(f"the demo compares a setting that fuses tokens with the baseline; {ttf!r} fuses none "
                         "(accepted: a TTF preset, vla-cache+ttf or ttf-kqv, each with :key=value)")
    labels = ["off", ttf] + ([KQV] if setting.kind != KQV else [])
    parsed = {"off": None, ttf: setting, KQV: parse_setting(KQV)}
    policies = {label: OpenVLAPolicy(loaded, setting=parsed[label], keep_history=label == ttf) for label in labels}
    records: dict[str, list] = {label: [] for label in labels}  # the first pass's records
    ms: dict[str, list[list[float]]] = {label: [] for label in labels}  # [frame][pass]
    for run in range(passes):
        for policy in policies.values():
            policy.reset()
        for index, frame in enumerate(frames):
            # Interleaved, in an order that turns each frame, so that no setting always runs first.
            order = labels[index % len(labels):] + labels[:index % len(labels)]
            for label in order:
                policy = policies[label]
                policy.act(frame, DEMO_INSTRUCTION, DEMO_UNNORM_KEY)
                if run == 0:
                    records[label].append(policy.last)
                    ms[label].append([policy.last.ms])
                else:
                    if policy.last.token_ids != records[label][index].token_ids:
                        raise RuntimeError(f"{label}: pass {run + 1} gave other actions than pass 1 at frame {index}")
                    ms[label][index].append(policy.last.ms)
        if run == 0:
            picture = save_png(_masks_picture(frames, policies[ttf]), out_dir / "ttf_masks.png")

    step_ms = {label: statistics.median(min(per_pass) for per_pass in ms[label][1:]) for label in labels}
    step_flops = {label: statistics.median(r.flops for r in records[label][1:]) for label in labels}
    rows = []
    for label in labels:
        pairs = list(zip(records["off"], records[label]))
        rows.append(dict(
            setting="off (baseline)" if label == "off" else label,
            fusion_rate=policies[label].stats.fusion_rate,
            gflops=step_flops[label] / 1e9,
            flops_ratio=step_flops[label] / step_flops["off"],
            ms=step_ms[label],
            ratio=step_ms[label] / step_ms["off"],
            same=sum(a.token_ids == b.token_ids for a, b in pairs),
            keyframes_equal=all(a.token_ids == b.token_ids for a, b in pairs if b.is_keyframe),
        ))
    return DemoResult(rows, picture, passes)


def _masks_picture(frames: np.ndarray, policy: OpenVLAPolicy):
    rows = []
    for tower in ("dino", "siglip"):
        tiles = []
        for frame, step in zip(frames, policy.fusion.history):
            pixel = step.pixel_changed[tower][0].cpu().numpy() if step.pixel_changed else None
            attention = step.attention_topk[0].cpu().numpy() if step.attention_topk is not None else None
            tiles.append(overlay_masks(frame, step.recompute[tower][0].cpu().numpy(), pixel, attention, step.is_keyframe))
        rows.append((tower, tiles))
    captions = [f"t={s.step}{' key' if s.is_keyframe else ''}" for s in policy.fusion.history]
    return mask_grid(rows, captions)


def format_table(result: DemoResult) -> str:
    rows = result.rows
    lines = [
        "| setting | fusion rate | GFLOPs/step | FLOPs / baseline | ms/step | ms / baseline | same actions as baseline "
        "| keyframes = baseline |",
        "|---|---|---|---|---|---|---|---|",
    ]
    total = rows[0]["same"]
    for r in rows:
        lines.append(
            f"| {r['setting']} | {r['fusion_rate']:.1%} | {r['gflops']:.3f} | {r['flops_ratio']:.3f} | {r['ms']:.1f} | "
            f"{r['ratio']:.3f} | {r['same']}/{total} | {'yes' if r['keyframes_equal'] else 'NO'} |"
        )
    lines += [
        "",
        "FLOPs are counted, matmul by matmul, so load does not move them: TTF recomputes every patch and adds its "
        "masks (its overhead), ttf-kqv also skips the fused tokens' K/V projections. ms/step is the least of "
        f"{result.passes} interleaved passes per frame, then the median over the frames after the first; on a busy "
        "machine it is still the rougher figure (benchmarks/step_time.py measures the ratio).",
    ]
    return "\n".join(lines)


def run_libero_demo(out_dir: str | Path = "out/demo/libero", max_steps: int | None = None, checkpoint: str | None = None,
                    ttf: str = "libero"):
    """A real LIBERO closed loop: one libero_object episode (task `DEMO_TASK`, initial state `DEMO_INIT`),
    baseline and TTF, with mask videos; `max_steps` None runs the suite's whole budget."""
    import shutil

    from .models.defaults import DEMO_INIT, DEMO_TASK, default_checkpoint
    from .evaluation.libero_eval import EvalConfig, evaluate

    out_dir = Path(out_dir)
    shutil.rmtree(out_dir, ignore_errors=True)  # a demo starts afresh; `ttf-vla eval` is the resumable one
    config = EvalConfig(
        checkpoint=checkpoint or str(default_checkpoint()),
        suites=["libero_object"],
        settings=[f"off,{ttf}"],
        out=str(out_dir),
        trials=1,
        first_init=DEMO_INIT,
        tasks=[DEMO_TASK],
        max_steps=max_steps,
        video=True,
        workers=1,  # one after the other in this process: their policy times compare (concurrent ones would not)
    )
    return evaluate(config)
