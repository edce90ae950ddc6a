"""`ttf-vla train` and `ttf-vla recipe`: behaviour cloning, and the embedded model rebuilt from nothing."""

from __future__ import annotations

import dataclasses
import json
import sys

from ..models.defaults import checkpoint_arg


def register(subparsers) -> None:
    from .trainer import TrainConfig

    defaults = TrainConfig()
    train = subparsers.add_parser(
        "train",
        help="behaviour-clone a small OpenVLA (or OpenVLA-OFT: --arch oft) on demos (CPU), writing its checkpoint",
        description="Example: ttf-vla train --demos demos/object --out runs/object. Resumable: rerun the same command; "
        "--max-minutes stops cleanly (state saved) so long runs fit time limits.",
    )
    train.add_argument("--demos", required=True, help="`ttf-vla demos collect` folders, comma-separated (expert demos, DAgger rollouts)")
    train.add_argument("--out", required=True, help="run folder: train_state.pt, train_log.jsonl, checkpoint/")
    helps = {"arch": "openvla (action tokens, the third-person camera) or oft (L1 on 8-step chunks from both cameras and the "
                     "proprio; needs format-2 demos; docs/oft.md)",
             "tasks": "comma-separated task indices to train on (default: every task in the --demos folders)",
             "init": "a checkpoint folder of the same --size to start from, or an embedded model's name (fine-tuning; "
                     "default: random weights)",
             "brightness": "photometric jitter as OpenVLA's fine-tuning: max added brightness delta (default 0.2; 0 = off)",
             "contrast": "contrast factor in [1 - c, 1 + c] (default 0.2; 0 = off)",
             "saturation": "saturation factor in [1 - s, 1 + s] (default 0.2; 0 = off)",
             "hue": "max hue shift in turns of the hue circle (default 0.05; 0 = off)",
             "task_weights": "task=weight,...: draw a task's samples this many times as often (e.g. 3=3; others weigh 1)",
             "task_folders": "task=folder+folder,...: take a task's episodes from these --demos folders alone, named by "
                             "their last path component (e.g. 3=demos-bbq: new bbq sauce demos replace the old ones)",
             "align_to": "a teacher checkpoint (drift alignment, docs/training.md section 5): train the towers and "
                         "projector, decoder frozen, to give on each twin frame (`demos collect --twin-look`) the patch "
                         "tokens and action-bin distribution the teacher gives on its clean frame; --init defaults to it; "
                         "centre crops, so pass --brightness 0 --contrast 0 --saturation 0 --hue 0",
             "precision": "fp32 (default) or bf16: bfloat16 autocast for the forward pass, weights and AdamW stay fp32 "
                          "(1.4x samples/s on a CPU with avx512_bf16)"}
    for field in dataclasses.fields(TrainConfig):
        flag = "--" + field.name.replace("_", "-")
        kind = checkpoint_arg if field.name in ("init", "align_to") else type(getattr(defaults, field.name))
        train.add_argument(flag, type=kind, default=getattr(defaults, field.name),
                           help=helps.get(field.name, f"(default {getattr(defaults, field.name)})"))
    train.add_argument("--max-minutes", type=float, default=None, help="save and stop after this long (resume with the same command)")
    train.add_argument("--allow-sim-drift", action="store_true",
                       help="train on demos collected on a simulator stack that is not the benchmark's (MuJoCo 3.3.2); "
                            "train.json records every folder's stack")
    train.add_argument("--dry-run", action="store_true",
                       help="check a resume's settings and episodes, print whether the run is done, saved at a step or new; train nothing")
    train.set_defaults(run=_train)

    from .recipe import DEFAULT_WORK, RECIPES, stage_names

    recipe = subparsers.add_parser(
        "recipe",
        help="rebuild the embedded model from nothing: demos, training, DAgger rounds, evaluation (resumable)",
        description="Runs every command of the embedded model's recipe in order; rerun it to resume. "
        "Example: ttf-vla recipe --work work/embedded, then ttf-vla recipe --work work/embedded --ship.",
    )
    recipe.add_argument("--work", default=DEFAULT_WORK, help=f"folder for the demos, runs and evaluation (default {DEFAULT_WORK})")
    recipe.add_argument("--model", default="openvla", choices=sorted(RECIPES),
                        help="openvla (the embedded default, the default) or oft (the OpenVLA-OFT model: the shared "
                             "demos and its own, its VLA started from the shipped OpenVLA model)")
    every_stage = list(dict.fromkeys(name for stages, _ in RECIPES.values() for name in stage_names(stages)))
    recipe.add_argument("--until", default=None, choices=every_stage, help="stop after this stage")
    recipe.add_argument("--from", dest="start", default=None, choices=every_stage, metavar="STAGE",
                        help="start at this stage, the ones before it taken as done (their outputs must be in --work: "
                             "e.g. a shipped model copied in as the run it came from)")
    recipe.add_argument("--max-minutes", type=float, default=None,
                        help="stop after this long: training saves its state, other stages stop where they are; rerun "
                             "the same command to resume (exit code 3 when time ran out first)")
    recipe.add_argument("--precision", default="auto", choices=("auto", "bf16", "fp32"),
                        help="the training stages' precision: auto (the default) keeps the recipe's bf16 on a CPU with "
                             "AVX512-BF16 or AMX and runs fp32 on one without, where bf16 is emulated and over 20x "
                             "slower (the numbers differ a little); bf16 or fp32 force one")
    instead = recipe.add_mutually_exclusive_group()
    instead.add_argument("--list", action="store_true", help="print the commands and their expected wall time, run nothing")
    instead.add_argument("--status", action="store_true",
                         help="print how far each stage is in --work (each started stage's command with --dry-run), run nothing")
    instead.add_argument("--ship", action="store_true",
                         help="run nothing; copy the finished model into the package's embedded checkpoint folder")
    recipe.set_defaults(run=_recipe)


def _train(args) -> int:
    from .run import dry_run, train
    from .trainer import TrainConfig

    config = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
    folders = [d for d in args.demos.split(",") if d.strip()]
    if args.dry_run:
        print(dry_run(folders, args.out, config))
        return 0
    info = train(folders, args.out, config, max_minutes=args.max_minutes, allow_sim_drift=args.allow_sim_drift)
    print(json.dumps({k: info[k] for k in ("step", "train_seconds", "parameters", "data")}, indent=2))
    return 0


def _recipe(args) -> int:
    from ..models.defaults import DEFAULT_CHECKPOINT, OFT_CHECKPOINT
    from .recipe import RECIPES, recipe_status, run_recipe, ship

    stages, final_run = RECIPES[args.model]
    if args.ship:
        if args.model == "oft":
            print(f"shipped {ship(args.work, OFT_CHECKPOINT, run=final_run)}")
            return 0
        path = ship(args.work, DEFAULT_CHECKPOINT, run=final_run)
        print(f"shipped {path}; regenerate the regression frames with .venv/bin/python tests/data/make_heldout_demo_frames.py")
        return 0
    precision = _recipe_precision(args.precision)
    if args.status:
        return 0 if recipe_status(args.work, stages, precision) else 1
    if args.list:
        for stage in stages:
            print(f"# {stage.name}: {stage.what} (about {stage.minutes:.0f} min)\n"
                  f"ttf-vla {' '.join(stage.argv(args.work, precision))}")
        print(f"# total: about {sum(s.minutes for s in stages) / 60:.1f} h on a 2-core CPU")
        return 0
    return 0 if run_recipe(args.work, stages, until=args.until, max_minutes=args.max_minutes, precision=precision,
                           start=args.start) else 3


def _recipe_precision(requested: str) -> str | None:
    """The precision the recipe's training stages get: None keeps each stage's own (`auto` on a CPU that runs
    bf16 natively), `fp32` where bf16 would be emulated, said on stderr."""
    if requested != "auto":
        return requested
    from .trainer import bf16_is_native

    if bf16_is_native():
        return None
    print("this CPU has neither AVX512-BF16 nor AMX, so bf16 would be emulated (over 20x slower): the recipe's "
          "training stages run in fp32 (--precision bf16 keeps the recipe's)", file=sys.stderr)
    return "fp32"
