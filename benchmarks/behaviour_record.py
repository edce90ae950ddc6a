"""Record what the package computes, to prove that a restructuring changed nothing.

    .venv/bin/python benchmarks/behaviour_record.py --out before.json        # on the old tree
    .venv/bin/python benchmarks/behaviour_record.py --out after.json --compare before.json

It records, with every clock reading left out: `ttf-vla act --json` over every setting on the tiny OpenVLA,
the embedded model and the tiny OpenVLA-OFT (action tokens, chunks, masks, reuse counts, FLOPs); the server's
answers to one fixed request sequence per family; and a short `ttf-vla eval libero` per family (outcomes,
action digests, fusion counts). It talks to the package through its command line and HTTP only, so that it
runs unchanged on either side of a restructuring. About 3 minutes on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import urllib.request
from pathlib import Path

import numpy as np
import torch

OPENVLA_SETTINGS = ["off", "libero", "real-robot", "pixel-only", "attention-only", "paper-literal", "noise-aware",
                    "libero:K=2,k=20", "libero:refresh=rolling,K=3", "vla-cache", "vla-cache+ttf", "ttf-kqv",
                    "ttf-kqv:towers=1"]
OFT_SETTINGS = ["off", "libero", "pixel-only", "attention-only", "libero:K=2,k=20"]
TIMES = {"ms", "phase_ms", "policy_ms", "policy_step_ms", "env_ms", "episode_s", "reset_ms", "env_build_ms", "worker",
         "video", "simulator"}
INSTRUCTION = "pick up the alphabet soup and place it in the basket"
KEY = "libero_object_no_noops"


def untimed(value):
    """`value` without the fields that read a clock (or name a process)."""
    if isinstance(value, dict):
        return {k: untimed(v) for k, v in value.items() if k not in TIMES}
    if isinstance(value, list):
        return [untimed(v) for v in value]
    return value


def cli(argv: list[str]) -> tuple[int, str]:
    from ttf_vla.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    if code != 0:
        raise RuntimeError(f"ttf-vla {' '.join(argv)} exited {code}: {err.getvalue()[-2000:]}")
    return code, out.getvalue()


def act_lines(checkpoint: str, settings: list[str], folder: Path, oft: bool) -> dict:
    from ttf_vla.quickstart import moving_object_frames

    frames = moving_object_frames(6)
    np.save(folder / "frames.npy", frames)
    extra = []
    if oft:
        np.save(folder / "wrist.npy", frames[:, ::-1].copy())
        np.save(folder / "proprio.npy", np.linspace(-0.2, 0.2, 6 * 8).reshape(6, 8))
        extra = ["--wrist-frames", str(folder / "wrist.npy"), "--proprio", str(folder / "proprio.npy")]
    found = {}
    for setting in settings:
        torch.manual_seed(0)
        _, out = cli(["act", "--checkpoint", checkpoint, "--frames", str(folder / "frames.npy"), "--instruction", INSTRUCTION,
                      "--unnorm-key", KEY, "--ttf", setting, "--json", *extra])
        found[setting] = [untimed(json.loads(line)) for line in out.splitlines()]
    return found


def server_answers(checkpoint_dir: str, oft: bool) -> list:
    from ttf_vla.quickstart import moving_object_frames
    try:  # where it lives now; before the policy interface it was in models.checkpoints
        from ttf_vla.policies import load_any_checkpoint
    except ImportError:
        from ttf_vla.models.checkpoints import load_any_checkpoint
    from ttf_vla.serving import jsonnumpy
    from ttf_vla.serving.server import create_app, serve_in_thread

    checkpoint = load_any_checkpoint(checkpoint_dir, dtype=torch.float32)
    frames = moving_object_frames(5, size=256)
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    answers = []
    with serve_in_thread(create_app(checkpoint, "libero")) as url:
        def post(path: str, payload: dict):
            request = urllib.request.Request(url + path, data=jsonnumpy.dumps(payload).encode(), method="POST")
            request.add_header("Content-Type", "application/json")
            with opener.open(request, timeout=60) as response:
                headers = {k: v for k, v in response.headers.items() if k.lower().startswith("x-ttf") and k.lower() != "x-ttf-ms"}
                return jsonnumpy.loads(response.read()), headers

        for step, frame in enumerate(frames):
            payload = {"instruction": INSTRUCTION, "unnorm_key": KEY, "session": "robot-a"}
            if oft:
                payload.update(full_image=frame, wrist_image=frame[::-1].copy(), state=np.full(8, 0.01 * step))
            else:
                payload["image"] = frame
            answer, headers = post("/act", payload)
            answers.append({"answer": np.asarray(answer, np.float64).round(12).tolist(), "headers": headers})
            if step == 2:
                post("/reset", {"session": "robot-a"})
    return answers


def eval_lines(checkpoint: str, folder: Path) -> list:
    cli(["eval", "libero", "--checkpoint", checkpoint, "--tasks", "0", "--trials", "1", "--max-steps", "12",
         "--ttf", "off,libero", "--out", str(folder)])
    lines = [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()]
    return sorted((untimed(line) for line in lines), key=lambda line: line["setting"])


def record() -> dict:
    from ttf_vla.models.defaults import default_checkpoint
    from ttf_vla.models.oft import make_oft_checkpoint
    from ttf_vla.models.openvla import make_checkpoint

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        tiny = str(make_checkpoint(tmp / "tiny", seed=0))
        oft = str(make_oft_checkpoint(tmp / "oft", seed=0))
        embedded = str(default_checkpoint())
        result = {}
        for name, checkpoint, settings, is_oft in [("tiny-openvla", tiny, OPENVLA_SETTINGS, False),
                                                   ("embedded", embedded, OPENVLA_SETTINGS, False),
                                                   ("tiny-oft", oft, OFT_SETTINGS, True)]:
            folder = tmp / f"act-{name}"
            folder.mkdir()
            print(f"act: {name}", file=sys.stderr, flush=True)
            result[f"act/{name}"] = act_lines(checkpoint, settings, folder, is_oft)
        for name, checkpoint, is_oft in [("tiny-openvla", tiny, False), ("tiny-oft", oft, True)]:
            print(f"serve: {name}", file=sys.stderr, flush=True)
            result[f"serve/{name}"] = server_answers(checkpoint, is_oft)
            print(f"eval libero: {name}", file=sys.stderr, flush=True)
            result[f"eval/{name}"] = eval_lines(checkpoint, tmp / f"eval-{name}")
    return result


def compare(before: dict, after: dict) -> list[str]:
    """What differs, by section and item; empty when everything is identical."""
    problems = []
    for section in sorted(set(before) | set(after)):
        if section not in before or section not in after:
            problems.append(f"{section}: only {'after' if section in after else 'before'}")
            continue
        b, a = before[section], after[section]
        items = b.keys() if isinstance(b, dict) else range(len(b))
        if (sorted(b) if isinstance(b, dict) else len(b)) != (sorted(a) if isinstance(a, dict) else len(a)):
            problems.append(f"{section}: other items")
            continue
        problems += [f"{section}[{item}] differs" for item in items if b[item] != a[item]]
    return problems


def counts(result: dict) -> str:
    acts = sum(len(lines) for section, per in result.items() if section.startswith("act/") for lines in per.values())
    answers = sum(len(v) for k, v in result.items() if k.startswith("serve/"))
    episodes = sum(len(v) for k, v in result.items() if k.startswith("eval/"))
    return f"{acts} act lines, {answers} server answers, {episodes} episodes"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="JSON file to write")
    parser.add_argument("--compare", default=None, help="an earlier record: exit 1 if anything differs")
    args = parser.parse_args()
    result = record()
    Path(args.out).write_text(json.dumps(result, sort_keys=True))
    print(f"recorded {counts(result)} to {args.out}")
    if args.compare:
        problems = compare(json.loads(Path(args.compare).read_text()), json.loads(Path(args.out).read_text()))
        for problem in problems:
            print(f"- {problem}")
        print("identical to " + args.compare if not problems else f"{len(problems)} differences from {args.compare}")
        return 1 if problems else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
