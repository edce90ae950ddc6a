"""`ttf-vla demos collect|summary`: scripted LIBERO demonstrations (and DAgger rollouts) for behaviour cloning."""

from __future__ import annotations

import sys

from ..models.defaults import checkpoint_arg
from .store import parse_task_indices


def register(subparsers) -> None:
    demos = subparsers.add_parser("demos", help="scripted LIBERO demonstrations for behaviour cloning")
    demo_commands = demos.add_subparsers(dest="demos_command", required=True)
    collect = demo_commands.add_parser(
        "collect",
        help="run the privileged-state expert on random placements and keep its successful episodes",
        description="Example: ttf-vla demos collect --suite libero_object --tasks 0,1,2 --episodes 50 --out demos/object. "
        "Resumable: rerun the same command after a kill.",
    )
    collect.add_argument("--suite", default="libero_object", help="only libero_object has an expert so far")
    collect.add_argument("--tasks", default="0,1,2", help="comma-separated task indices (default 0,1,2)")
    collect.add_argument("--episodes", type=int, default=50, help="successful episodes to keep per task")
    collect.add_argument("--max-attempts", type=int, default=0, help="attempts per task before giving up (default 2 x --episodes)")
    collect.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian added to the executed translation (DART); the stored action is clean")
    collect.add_argument("--gripper-noise", type=float, default=0.0,
                         help="per-step chance of a 5-15 step burst of inverted gripper commands, so the demos show recoveries")
    collect.add_argument("--policy", default="", metavar="CHECKPOINT", type=checkpoint_arg,
                         help="DAgger: this checkpoint drives (TTF off; OpenVLA-OFT runs each chunk open loop, as its protocol) "
                              "and the expert labels each state; every rollout is kept")
    collect.add_argument("--beta", type=float, default=0.0,
                         help="with --policy: per-step chance of executing the expert's action instead of the policy's")
    collect.add_argument("--side-approach", type=float, default=0.0, metavar="METRES",
                         help="the expert comes down this far behind the object (the robot's side) and slides in at the "
                              "grip height, so the hand is above the object only once it holds it (default 0)")
    collect.add_argument("--grip-below-top", type=float, default=0.02, metavar="METRES",
                         help="with --side-approach: how far below the object's top the hand grips, at most (default "
                              "0.02; the palm, 33 mm above the grip, then clears the top by 13 mm)")
    collect.add_argument("--max-steps", type=int, default=0, help="steps per attempt (default: the suite's evaluation budget)")
    collect.add_argument("--scene", default="", metavar="PERTURBATION",
                         help="a scene perturbation drawn anew at each attempt's reset, from its seed, e.g. "
                              "texture:srgb=0.5,gain=0.15 (domain randomisation against renderer drift; docs/training.md)")
    collect.add_argument("--twin-look", default="", metavar="PERTURBATION",
                         help="render every stored frame a second time, from the same state, in this texture look "
                              "(texture:marked=1: MuJoCo 3.17's), stored as twin_frames: pairs for `train --align-to`")
    collect.add_argument("--twin-drives", type=float, default=0.0, metavar="SHARE",
                         help="with --policy and --twin-look: the share of rollouts the policy drives from the twin "
                              "look's view, so the pairs cover the states a drifted policy reaches (default 0)")
    collect.add_argument("--seed", type=int, default=0, help="base of the placement seeds")
    collect.add_argument("--allow-sim-drift", action="store_true",
                         help="collect on a simulator stack that is not the benchmark's (MuJoCo 3.3.2); demos.json records it")
    collect.add_argument("--workers", type=int, default=1, help="processes, each with its own env")
    collect.add_argument("--out", required=True)
    collect.add_argument("--dry-run", action="store_true",
                         help="check the simulator and the folder's settings, print the episodes kept per task, run nothing")
    collect.set_defaults(run=_collect)

    summary = demo_commands.add_parser("summary", help="the expert's success and the data size of a demos folder")
    summary.add_argument("dir")
    summary.set_defaults(run=_summary)


def _collect(args) -> int:
    from . import collect as demos

    if args.suite != "libero_object":
        raise ValueError(f"the scripted expert handles libero_object only, got --suite {args.suite}")
    config = demos.CollectConfig(suite=args.suite, tasks=parse_task_indices(args.tasks), episodes=args.episodes, max_attempts=args.max_attempts,
                                 noise=args.noise, gripper_noise=args.gripper_noise, policy=args.policy, beta=args.beta,
                                 side_approach=args.side_approach, grip_below_top=args.grip_below_top,
                                 max_steps=args.max_steps, seed=args.seed, workers=args.workers, scene=args.scene,
                                 allow_sim_drift=args.allow_sim_drift, twin_look=args.twin_look,
                                 twin_drives=args.twin_drives)
    if args.dry_run:
        print(demos.dry_run(config, args.out))
        return 0
    summary = demos.collect(config, args.out)
    print(demos.summary_table(summary, policy_driven=bool(args.policy)))
    short = [t for t, s in summary.items() if s["kept"] < args.episodes]
    if short:
        print(f"tasks {short} reached their attempt cap before {args.episodes} kept episodes", file=sys.stderr)
    return 0


def _summary(args) -> int:
    from . import collect as demos
    from .store import read_manifest
    from ..envs.simulator import describe_stack, stack_drift

    manifest = read_manifest(args.dir)
    print(demos.summary_table(demos.summarize(args.dir), policy_driven=bool(manifest.get("policy"))))
    stack = manifest.get("simulator")
    if stack is None:
        print("simulator: not recorded (collected before demos.json recorded it)")
    else:
        drift = stack_drift(stack)
        verdict = f"not the benchmark's: {'; '.join(drift)}" if drift else "the benchmark's"
        print(f"simulator: {describe_stack(stack)} ({verdict})")
    return 0
