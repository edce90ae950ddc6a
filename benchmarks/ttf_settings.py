"""Which TTF settings suit a model: open-loop replay of held-out demonstration episodes.

    .venv/bin/python benchmarks/ttf_settings.py --demos work/demos-object [--checkpoint DIR] [--json out.json]

Every setting sees the same frames (the expert's trajectory, through evaluation's centre crop) and
answers each one; we compare its action with the baseline's and with the expert's. No simulator runs,
so this isolates what token reuse does to the model's answers from closed-loop drift. The episodes are
the ones `ttf-vla train` held out (every n-th episode), so the model never trained on them.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch

from ttf_vla.models.defaults import default_checkpoint
from ttf_vla.demos.store import kept_episodes, read_episode
from ttf_vla.envs.preprocess import center_crop_resize, policy_action, postprocess_action
from ttf_vla.models.openvla import load_checkpoint
from ttf_vla.policies import Observation, OpenVLAPolicy

NO_MOTION = 0.01  # action units: |x|, |y|, |z| all below this is "stand still"
SETTINGS = ["off", "libero", "pixel-only", "attention-only", "libero:layer=0", "libero:layer=2", "libero:k=120",
            "libero:tau=0.06", "attention-only:k=120", "libero:attention=action"]


def replay(checkpoint, episodes, settings: list[str], unnorm_key: str) -> list[dict]:
    policies = [OpenVLAPolicy(checkpoint, setting=s) for s in settings]
    per = {s: dict(same_tokens=[], l1_baseline=[], l1_expert=[], gripper_expert=[], no_motion=[]) for s in settings}
    for episode in episodes:
        for policy in policies:
            policy.reset()
        expert = policy_action(episode.actions)
        for t, frame in enumerate(episode.frames):
            image = center_crop_resize(frame)
            actions = [policy.infer(Observation({"primary": image}, episode.instruction, unnorm_key=unnorm_key))[0] for policy in policies]
            tokens = [policy.last.token_ids for policy in policies]
            for s, action, ids in zip(settings, actions, tokens):
                per[s]["same_tokens"].append(float(ids == tokens[0]))
                per[s]["l1_baseline"].append(float(np.abs(action[:3] - actions[0][:3]).mean()))
                per[s]["l1_expert"].append(float(np.abs(action[:3] - expert[t, :3]).mean()))
                per[s]["gripper_expert"].append(float(postprocess_action(action)[6] == postprocess_action(expert[t])[6]))
                per[s]["no_motion"].append(float(np.abs(action[:3]).max() < NO_MOTION))
    rows = [dict(setting="expert", attention_layer=None, fusion_rate=0.0, same_tokens=float("nan"), l1_baseline=float("nan"),
                 l1_expert=0.0, gripper_expert=1.0,
                 no_motion=statistics.fmean(float(np.abs(a[:3]).max() < NO_MOTION) for e in episodes for a in e.actions))]
    for s, policy in zip(settings, policies):
        values = per[s]
        rows.append(dict(setting=s, attention_layer=None if policy.ttf_config is None else policy.ttf_config.attention_layer,
                         fusion_rate=policy.stats.fusion_rate,
                         **{k: statistics.fmean(v) for k, v in values.items()}))
    return rows


def format_table(rows: list[dict], frames: int, episodes: int) -> str:
    lines = [
        f"open-loop replay of {episodes} held-out demo episodes ({frames} frames); position error in action units (1 = 5 cm command)",
        "",
        "| setting | layer | fusion rate | same 7 tokens as baseline | mean abs xyz diff to baseline | mean abs xyz error to expert | gripper = expert | no motion |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["setting"] == "expert":  # the labels themselves: only the no-motion share means anything
            lines.append(f"| expert (the labels) | - | - | - | - | - | - | {r['no_motion']:.1%} |")
            continue
        layer = "-" if r["attention_layer"] is None else r["attention_layer"]
        lines.append(f"| {r['setting']} | {layer} | {r['fusion_rate']:.1%} | {r['same_tokens']:.1%} | {r['l1_baseline']:.3f} | "
                     f"{r['l1_expert']:.3f} | {r['gripper_expert']:.1%} | {r['no_motion']:.1%} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", required=True, help="the demos folder the model was trained on")
    parser.add_argument("--checkpoint", default=None, help="default: the embedded model")
    parser.add_argument("--every-nth", type=int, default=20, help="the training run's --val-every-nth-episode")
    parser.add_argument("--settings", default=";".join(SETTINGS), help="labels separated by ';', the first is the baseline")
    parser.add_argument("--unnorm-key", default="libero_object_no_noops")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    checkpoint = load_checkpoint(args.checkpoint or default_checkpoint(), dtype=torch.float32)
    paths = kept_episodes(args.demos)
    held_out = [read_episode(p) for i, p in enumerate(paths) if i % args.every_nth == args.every_nth - 1]
    if not held_out:
        raise SystemExit(f"no held-out episodes: {len(paths)} episodes, every {args.every_nth}th held out")
    rows = replay(checkpoint, held_out, args.settings.split(";"), args.unnorm_key)
    frames = sum(len(e.actions) for e in held_out)
    print(format_table(rows, frames, len(held_out)))
    if args.json:
        args.json.write_text(json.dumps(dict(episodes=len(held_out), frames=frames, rows=rows), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
