"""Rebuild heldout_demo_frames.npz: two frames from each held-out expert demo episode, as the policy sees
them (centre crop), the expert's action, and the embedded model's tokens for them.

    .venv/bin/python tests/data/make_heldout_demo_frames.py [--inherit tests/data/heldout_demo_frames.npz]

The demos folders, tasks and --val-every-nth-episode are the shipped run's (its train.json); episodes are
numbered as the trainer numbers them, so "held out" means what it meant in training. DAgger folders count for
the numbering but give no frames: their frames show the policy's own states. `--inherit FILE` keeps the frames
of FILE, made for the run this one was fine-tuned from (its `--init`), that come from folders this run does not
train on, their tokens recomputed: held out of its ancestors and never seen by it (run9, fine-tuned on
randomised scenes alone, keeps run8's; its own held-out salad dressing episode is a DAgger one; run10, aligned
on its teacher's rollouts alone, keeps run9's). Each frame records the name of its demos folder.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ttf_vla.models.defaults import default_checkpoint
from ttf_vla.demos.store import MANIFEST_FILE, read_episode
from ttf_vla.envs.preprocess import center_crop_resize, policy_action
from ttf_vla.models.openvla import load_checkpoint
from ttf_vla.policies import OpenVLAPolicy
from ttf_vla.training import TrainConfig
from ttf_vla.training.data import select_episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--inherit", default=None, help="the regression file of the run this one was fine-tuned from")
    args = parser.parse_args()
    torch.set_num_threads(1)
    run = json.loads((default_checkpoint() / "train.json").read_text())
    config = TrainConfig(tasks=run["config"].get("tasks", ""), task_folders=run["config"].get("task_folders", ""))
    every_nth = run["config"]["val_every_nth_episode"]
    policy = OpenVLAPolicy(load_checkpoint(default_checkpoint(), dtype=torch.float32), setting="off")
    frames, instructions, experts, tokens, sources = [], [], [], [], []
    if args.inherit:
        if not run["config"].get("init"):
            raise SystemExit("--inherit: the shipped run started from random weights, so no earlier run's frames are held out of it")
        inherited = np.load(args.inherit)
        own = {Path(root).name for root in run["data"]["folders"]}
        keep = np.array([str(name) not in own for name in inherited["folders"]], dtype=bool)
        frames += list(inherited["frames"][keep])
        instructions += [str(i) for i in inherited["instructions"][keep]]
        experts += list(inherited["expert_actions"][keep])
        sources += [str(n) for n in inherited["folders"][keep]]
    folders = run["data"]["folders"]
    expert_only = {Path(root): not json.loads((Path(root) / MANIFEST_FILE).read_text()).get("policy") for root in folders}
    numbered = select_episodes(folders, config.task_list(), config.folders())
    for i, (root, path) in enumerate(numbered):
        held_out = every_nth and i % every_nth == every_nth - 1
        if not held_out or not expert_only[root]:
            continue
        episode = read_episode(path)
        for t in (len(episode.actions) // 4, 3 * len(episode.actions) // 4):
            frames.append(center_crop_resize(episode.frames[t]))
            instructions.append(episode.instruction)
            experts.append(policy_action(episode.actions[t]))
            sources.append(Path(root).name)
    for frame, instruction in zip(frames, instructions):
        policy.reset()
        policy.act(frame, instruction, "libero_object_no_noops")
        tokens.append(policy.last.token_ids)
    out = Path(__file__).with_name("heldout_demo_frames.npz")
    np.savez_compressed(out, frames=np.stack(frames), instructions=np.array(instructions), expert_actions=np.stack(experts),
                        tokens=np.array(tokens), folders=np.array(sources))
    print(f"wrote {len(frames)} frames to {out} ({out.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
