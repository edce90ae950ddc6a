"""The `ttf-vla` command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ttf-vla", description="Temporal Token Fusion for VLA policies.")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser("demo", help="baseline vs TTF on a generated moving-object scene (tiny random model)")
    demo.add_argument("--out", default="out/demo", help="folder for the tiny checkpoint and the mask picture")
    demo.add_argument("--frames", type=int, default=12)
    demo.add_argument("--ttf", default="libero", help="TTF setting to compare against the baseline")
    demo.set_defaults(run=_demo)

    tiny = commands.add_parser("make-tiny-checkpoint", help="write a small random OpenVLA in the real checkpoint layout")
    tiny.add_argument("dir")
    tiny.add_argument("--size", default="tiny", choices=["tiny", "mid"])
    tiny.add_argument("--seed", type=int, default=0)
    tiny.set_defaults(run=_make_tiny)

    act = commands.add_parser("act", help="run a frame sequence through the policy, one line per frame")
    act.add_argument("--checkpoint", required=True, help="OpenVLA checkpoint directory")
    act.add_argument("--frames", required=True, help="a folder of PNG/JPEG frames (sorted by name) or a [T,H,W,3] uint8 .npy")
    act.add_argument("--instruction", required=True)
    act.add_argument("--unnorm-key", default=None, help="action statistics key (needed when the checkpoint has several)")
    act.add_argument("--ttf", default="libero", help="preset name, 'off', or preset:key=value,... (e.g. libero:keyframe=5)")
    act.add_argument("--json", action="store_true", help="print one JSON object per frame and nothing else on stdout")
    _add_model_args(act)
    act.set_defaults(run=_act)

    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, FileNotFoundError, TypeError, RuntimeError) as error:
        print(f"ttf-vla {args.command}: error: {error}", file=sys.stderr)
        return 2


def _add_model_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    parser.add_argument("--dtype", default="auto", choices=["auto", "bf16", "fp32"], help="auto = bf16 on CUDA, fp32 on CPU")


def _model_placement(args) -> tuple:
    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    dtype = {"bf16": torch.bfloat16, "fp32": torch.float32}.get(args.dtype)
    if dtype is None:
        dtype = torch.bfloat16 if str(device).startswith("cuda") else torch.float32
    return device, dtype


def _demo(args) -> int:
    from .demo import format_table, run_demo

    result = run_demo(args.out, num_frames=args.frames, ttf=args.ttf)
    print("Tiny OpenVLA, RANDOM weights (actions are meaningless), generated moving-object frames:\n")
    print(format_table(result.rows))
    print(f"\nmask picture: {result.picture}  (dimmed = reused, red = pixels changed, blue = attention top-k, magenta = both)")
    return 0


def _make_tiny(args) -> int:
    from .models.openvla import make_checkpoint

    path = make_checkpoint(args.dir, size=args.size, seed=args.seed)
    print(f"wrote a {args.size} random OpenVLA checkpoint to {path}")
    return 0


def load_frames(path: str | Path) -> np.ndarray:
    """A folder of images (sorted by name) or a .npy array -> [T, H, W, 3] uint8."""
    from PIL import Image

    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not files:
            raise ValueError(f"{path} holds no .png/.jpg frames")
        frames = np.stack([np.asarray(Image.open(f).convert("RGB")) for f in files])
    elif path.suffix == ".npy" and path.is_file():
        frames = np.load(path)
    else:
        raise FileNotFoundError(f"--frames {path}: expected a folder of PNG/JPEG frames or a .npy file")
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be [T, H, W, 3] uint8, got shape {frames.shape} dtype {frames.dtype}")
    return frames


def _act(args) -> int:
    from .fusion import parse_ttf
    from .models.openvla import load_checkpoint
    from .policy import OpenVLAPolicy

    ttf = parse_ttf(args.ttf)
    frames = load_frames(args.frames)
    device, dtype = _model_placement(args)
    checkpoint = load_checkpoint(args.checkpoint, dtype=dtype, device=device)
    policy = OpenVLAPolicy(checkpoint, ttf=ttf)
    for frame in frames:
        policy.act(frame, args.instruction, args.unnorm_key)
        record = policy.last.to_json()
        if args.json:
            print(json.dumps(record), flush=True)
        else:
            reused = ", ".join(f"{t} {n}" for t, n in record["reused"].items())
            action = " ".join(f"{a:+.4f}" for a in record["action"])
            print(f"step {record['step']:3d} {'key' if record['keyframe'] else '   '}  reused {reused}  {record['ms']:7.1f} ms  action {action}")
    if not args.json and policy.fusion is not None:
        print(f"fusion rate {policy.stats.fusion_rate:.1%} over {policy.stats.queries} queries")
    return 0


if __name__ == "__main__":
    sys.exit(main())
