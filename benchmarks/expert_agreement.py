"""How closely a checkpoint follows the scripted expert on the expert's own states (a behaviour-cloning check).

    MUJOCO_GL=egl .venv/bin/python benchmarks/expert_agreement.py --checkpoint DIR [--task 0] [--init 1] [--every 4]

The expert drives one libero_object episode from a stored initial state; every `--every` steps the checkpoint
is asked what it would do there (TTF off, its own protocol: OpenVLA one action, OFT a chunk of 8). Per query:
the mean absolute difference of its position and rotation actions from the expert's next ones (in [-1, 1]
units) and the share of gripper commands it gets right. A model that agrees here but fails closed loop fails
on states of its own making (compounding error), which DAgger rollouts address.
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch

from ttf_vla.models.defaults import checkpoint_arg


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, type=checkpoint_arg, help="OpenVLA or OpenVLA-OFT checkpoint folder")
    parser.add_argument("--task", type=int, default=0, help="libero_object task index (default 0)")
    parser.add_argument("--init", type=int, default=1, help="stored initial state (default 1)")
    parser.add_argument("--every", type=int, default=4, help="ask the checkpoint every N expert steps (default 4)")
    parser.add_argument("--side-approach", type=float, default=0.06, help="the expert's option, as in the recipe")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.every < 1:
        parser.error(f"--every must be >= 1, got {args.every}")
    torch.set_num_threads(args.threads)

    from ttf_vla.demos.collect import Driver
    from ttf_vla.policies import load_any_checkpoint
    from ttf_vla.envs.tasks import unnorm_key_for_suite  # the model first: timm after MuJoCo's EGL segfaults

    checkpoint = load_any_checkpoint(args.checkpoint, dtype=torch.float32)
    driver = Driver(checkpoint, unnorm_key_for_suite(checkpoint.norm_stats, "libero_object"))

    from ttf_vla.demos.expert import ScriptedExpert
    from ttf_vla.envs.libero import LiberoEnv, proprio
    from ttf_vla.envs.tasks import max_steps

    with LiberoEnv("libero_object", args.task, wrist=True) as env:
        obs = env.reset(args.init)
        expert = ScriptedExpert(env, side_approach=args.side_approach)
        expert.reset(obs)
        answers, actions, done = {}, [], False
        for step in range(max_steps("libero_object")):
            if step % args.every == 0:
                driver.reset()  # a fresh query here, not the rest of an earlier chunk
                frame, wrist, state = env.frame(obs), env.wrist_frame(obs), proprio(obs)
                chunk = driver.policy.chunk_size if driver.chunked else 1
                answers[step] = np.stack([driver.act(frame, wrist, state, env.instruction) for _ in range(chunk)])
            actions.append(expert.act(obs))
            obs, done = env.step(actions[-1])
            if done:
                break
    actions = np.stack(actions)
    print(f"task {args.task}, init {args.init}: the expert {'succeeded' if done else 'failed'} in {len(actions)} steps")
    print("| step | position L1 | rotation L1 | gripper right |\n|---|---|---|---|")
    rows = []
    for step, answer in answers.items():
        expert_next = actions[step:step + len(answer)]
        answer = answer[:len(expert_next)]
        row = (np.abs(answer[:, :3] - expert_next[:, :3]).mean(), np.abs(answer[:, 3:6] - expert_next[:, 3:6]).mean(),
               (np.sign(answer[:, 6]) == np.sign(expert_next[:, 6])).mean())
        rows.append(row)
        print(f"| {step} | {row[0]:.3f} | {row[1]:.3f} | {row[2]:.0%} |")
    medians = [statistics.median(column) for column in zip(*rows)]
    print(f"\nmedian over {len(rows)} queries: position L1 {medians[0]:.3f}, rotation L1 {medians[1]:.3f}, "
          f"gripper right {medians[2]:.0%}")


if __name__ == "__main__":
    main()
