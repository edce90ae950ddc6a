"""The embedded model's recipe: every command that rebuilds it from nothing, in order, resumable.

Each stage is one `ttf-vla` command line, run as a subprocess exactly as a user would type it. Every
command resumes where it stopped (demo collection skips finished attempts, training reloads its state,
evaluation skips finished episodes), so rerunning the recipe after a kill, or on another day, picks up
where it was. `{work}` in a command is the work folder; nothing is written outside it until `ship`.

    make embedded-model                       # = ttf-vla recipe --work work/embedded
    ttf-vla recipe --work DIR --list          # the commands, with their expected wall time here
    ttf-vla recipe --work DIR --ship          # then copy the result into the package (assets/)
    ttf-vla recipe --model oft --work DIR     # the OpenVLA-OFT model: the same demos, its own, then OFT training

The DAgger rollouts depend on the checkpoint that drives them, so a rebuild gives a close model, not the
same bits. Minutes are measured on this project's 2-core CPU machine (docs/training.md).
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from ..runs.processes import die_with_parent

DEFAULT_WORK = "work/embedded"  # under the folder it runs from (a clone: git ignores /work/)
TASKS = "1,2,3,5,9"  # the libero_object targets that stand in front of the arm (docs/training.md)
EXPERT = ["--suite", "libero_object", "--side-approach", "0.06", "--workers", "2"]
TRAIN = ["--precision", "bf16", "--tasks", TASKS]


@dataclass(frozen=True)
class Stage:
    name: str
    args: tuple[str, ...]  # `ttf-vla` arguments; `{work}` is the work folder
    minutes: float  # expected wall time on the 2-core machine
    what: str

    def argv(self, work: str | Path, precision: str | None = None) -> list[str]:
        """The command line; `precision` replaces a training stage's own (`--precision bf16` -> fp32)."""
        argv = [a.replace("{work}", str(work)) for a in self.args]
        if precision is not None and argv[0] == "train":
            if "--precision" in argv:
                argv[argv.index("--precision") + 1] = precision
            else:
                argv += ["--precision", precision]
        return argv


def _finetune(run: str, driver: str, demos: str, steps: int, save_every: int, options: tuple[str, ...]) -> tuple[str, ...]:
    """`ttf-vla train` arguments: `steps` more from `driver`'s checkpoint on `demos`, into `run`."""
    return ("train", "--demos", demos, "--out", f"{{work}}/{run}", "--init", f"{{work}}/{driver}/checkpoint",
            "--steps", str(steps), "--lr", "2e-4", "--warmup", "30", "--save-every", str(save_every), *options)


def _rollouts(folder: str, driver: str, tasks: str, episodes: int, beta: float, noise: float, seed: int,
              expert: tuple[str, ...] = (), max_steps: int = 200) -> tuple[str, ...]:
    """`demos collect` arguments: `driver` runs the robot (the expert's action executed on a share `beta` of the
    steps, at most `max_steps` per rollout; 0 is the suite's budget), the expert (with the `expert` options)
    labels every state reached, into `{work}/folder`."""
    return ("demos", "collect", *EXPERT, *expert, "--tasks", tasks, "--episodes", str(episodes),
            "--policy", f"{{work}}/{driver}/checkpoint", "--beta", str(beta), "--noise", str(noise),
            "--max-steps", str(max_steps), "--seed", str(seed), "--out", f"{{work}}/{folder}")


def _dagger(round_: int, driver: str, beta: float, noise: float, seed: int, demos: str, minutes: tuple[float, float],
            tasks: str = TASKS, episodes: int = 10, expert: tuple[str, ...] = (), train: tuple[str, ...] = TRAIN,
            steps: int = 800, run: str = "") -> list[Stage]:
    """One DAgger round: rollouts of `driver` labelled by the expert (`_rollouts`), then a fine-tune of `steps`
    on everything so far, into `run` (default: run{round + 1})."""
    run = run or f"run{round_ + 1}"
    return [
        Stage(f"dagger{round_}", _rollouts(f"dagger{round_}", driver, tasks, episodes, beta, noise, seed, expert),
              minutes[0], f"rollouts of {driver}, labelled by the expert"),
        Stage(run, _finetune(run, driver, f"{demos},{{work}}/dagger{round_}", steps, steps // 2, train),
              minutes[1], f"fine-tune {driver} on the demos and rollouts so far"),
    ]


# The cream cheese was never learned (0/20 at baseline after run3 and run4, 0 of 30 DAgger rollouts of its own
# policies), and the model underfits (train and held-out token accuracy alike, about 0.73): from run5 on, the
# runs spend their capacity on the four other tasks.
SHIPPED_TASKS = "2,3,5,9"
SHIPPED = ("--precision", "bf16", "--tasks", SHIPPED_TASKS)
# run5 still failed the bbq sauce (0/10): its hand slid in 2 cm high and closed at the cap. Its new
# demonstrations grip 5 mm deeper and replace the old bbq episodes (--task-folders), then two DAgger rounds
# roll out the bbq sauce alone, drawn twice as often in training.
BBQ_EXPERT = ("--grip-below-top", "0.025")
BEFORE_BBQ = "{work}/demos,{work}/dagger1,{work}/dagger2,{work}/dagger3"
RANDOMISED_RUN = "run9"  # run8 fine-tuned in randomised scenes (below)
FINAL_RUN = "run10"  # what `--ship` copies (the package holds it): run9 aligned to the drift (below)


def _demos(tasks: str, minutes: float) -> Stage:
    """The expert demonstrations both models learn from (a task list may grow: collection resumes per task)."""
    return Stage("demos", ("demos", "collect", *EXPERT, "--tasks", tasks, "--episodes", "40", "--noise", "0.1",
                           "--gripper-noise", "0.01", "--out", "{work}/demos"),
                 minutes, "40 expert demonstrations per task, with DART and gripper-burst noise")


def _closed_loop(run: str, tasks: str, out: str, settings: str, *extra: str) -> tuple[str, ...]:
    """`eval libero` of `run`'s checkpoint: 20 initial states per task, two workers, into `{work}/out`."""
    return ("eval", "libero", "--checkpoint", f"{{work}}/{run}/checkpoint", "--tasks", tasks, "--ttf", settings,
            "--trials", "20", "--workers", "2", *extra, "--out", f"{{work}}/{out}")


def _eval(settings: str, *extra: str) -> tuple[str, ...]:
    return _closed_loop(FINAL_RUN, SHIPPED_TASKS, "eval", settings, *extra)


# Renderer drift (docs/training.md section 5): MuJoCo 3.3.3+ reads two of libero_object's textures as sRGB, and
# run8 fails every episode under that look. Demonstrations and DAgger rollouts in scenes whose textures are
# randomised in that family (read as sRGB or not, channel gains) teach run9 to look past it. They ran in fp32,
# on a CPU that emulates bf16.
SCENE = ("--scene", "texture:srgb=0.5,gain=0.15")
DRIFT = ("--precision", "fp32", "--tasks", SHIPPED_TASKS, "--task-weights", "3=2")


def _randomised(name: str, tasks: str, options: tuple[str, ...], minutes: tuple[float, float], what: str) -> list[Stage]:
    """A collection in randomised scenes: `tasks` with the recipe's expert, then the bbq sauce with its deeper grip."""
    def collect(folder: str, task_list: str, expert: tuple[str, ...]) -> tuple[str, ...]:
        return ("demos", "collect", *EXPERT, *expert, "--tasks", task_list, "--episodes", "15", *options, *SCENE,
                "--out", f"{{work}}/{folder}")

    return [Stage(name, collect(name, tasks, ()), minutes[0], what),
            Stage(f"{name}-bbq", collect(f"{name}-bbq", "3", BBQ_EXPERT), minutes[1], f"{what}: the bbq sauce, gripped 5 mm deeper")]


def _drift_stages(init: str) -> tuple[Stage, ...]:
    """From `init` (run8): randomised demos and a DAgger round, then run9 fine-tuned on them. A second round
    on the two weakest tasks (run9's own rollouts) made it worse on every task, clean and drifted
    (docs/training.md section 6), so the randomised scenes stop at run9."""
    folders = ",".join(f"{{work}}/{name}" for name in ("demos-scene", "demos-scene-bbq", "dagger6", "dagger6-bbq"))
    return (
        *_randomised("demos-scene", "2,5,9", ("--noise", "0.1", "--gripper-noise", "0.01", "--seed", "20000"), (15, 6),
                     "15 expert demonstrations per task in randomised scenes"),
        *_randomised("dagger6", "2,5,9", ("--policy", init, "--beta", "0.3", "--noise", "0.03", "--max-steps", "200",
                                          "--seed", "21000"), (23, 8),
                     "rollouts of run8 in randomised scenes (the expert's action on 30% of the steps), labelled by the expert"),
        Stage(RANDOMISED_RUN, ("train", "--demos", folders, "--out", f"{{work}}/{RANDOMISED_RUN}", "--init", init, "--steps", "800",
                          "--lr", "2e-4", "--warmup", "30", "--save-every", "400", *DRIFT),
              28, "fine-tune run8 on the randomised scenes alone"),
    )


# Still run9 lost 41% of its success under the real MuJoCo 3.17. Its own rollouts, every frame rendered twice from
# the same state (LIBERO's look and 3.17's, half the rollouts driven by the drifted view), teach a copy of it to
# see in 3.17's look what run9 sees in LIBERO's: its towers and projector trained, its decoder frozen
# (`train --align-to`, docs/training.md section 5).
DRIFT_LOOK = "texture:marked=1"
PAIRS = Stage("pairs", ("demos", "collect", *EXPERT, "--tasks", SHIPPED_TASKS, "--episodes", "10", "--policy",
                        f"{{work}}/{RANDOMISED_RUN}/checkpoint", "--noise", "0", "--max-steps", "0", "--twin-look", DRIFT_LOOK,
                        "--twin-drives", "0.5", "--seed", "50000", "--out", "{work}/pairs"),
              45, f"rollouts of {RANDOMISED_RUN}, every frame also in MuJoCo 3.17's look, about half driven by that view")
STILL = ("--brightness", "0", "--contrast", "0", "--saturation", "0", "--hue", "0")  # the alignment's centre crops
ALIGNED = Stage(FINAL_RUN, ("train", "--align-to", f"{{work}}/{RANDOMISED_RUN}/checkpoint", "--demos", "{work}/pairs",
                            "--out", f"{{work}}/{FINAL_RUN}", "--steps", "1000", "--batch-size", "16", "--lr", "1e-4",
                            "--warmup", "50", "--weight-decay", "0", "--save-every", "250", "--val-every-nth-episode", "10",
                            "--precision", "fp32", *STILL),
                40, f"{RANDOMISED_RUN} aligned to MuJoCo 3.17's look: towers and projector, the decoder frozen")


EMBEDDED: tuple[Stage, ...] = (
    _demos(TASKS, 85),
    Stage("run1", ("train", "--demos", "{work}/demos", "--out", "{work}/run1", "--steps", "5000", "--save-every", "500",
                   *TRAIN),
          90, "behaviour cloning from random weights, with OpenVLA's crop and photometric augmentation"),
    *_dagger(1, "run1", 0.3, 0.05, 5000, "{work}/demos", (10, 15)),
    *_dagger(2, "run2", 0.0, 0.03, 6000, "{work}/demos,{work}/dagger1", (18, 15)),
    # run3 still failed the cream cheese and the bbq sauce (0/20 and 4/19 at baseline; 17/20 on the salad
    # dressing): a third round rolls out those two alone, twice as often.
    *_dagger(3, "run3", 0.0, 0.03, 7000, "{work}/demos,{work}/dagger1,{work}/dagger2", (18, 15), tasks="1,3", episodes=20),
    Stage("run5", _finetune("run5", "run4", BEFORE_BBQ, 1600, 400, SHIPPED),
          34, "fine-tune run4 on the four tasks it can learn, twice as long"),
    Stage("demos-bbq", ("demos", "collect", *EXPERT, *BBQ_EXPERT, "--tasks", "3", "--episodes", "40", "--noise", "0.1",
                        "--gripper-noise", "0.01", "--out", "{work}/demos-bbq"),
          15, "40 new bbq sauce demonstrations, gripped 5 mm deeper (the same placements as demos)"),
    Stage("run6", _finetune("run6", "run5", f"{BEFORE_BBQ},{{work}}/demos-bbq", 600, 300,
                            ("--task-folders", "3=demos-bbq", *SHIPPED)),
          12, "fine-tune run5 with the new bbq sauce demonstrations in place of the old bbq episodes"),
    *_dagger(4, "run6", 0.0, 0.03, 8000, f"{BEFORE_BBQ},{{work}}/demos-bbq", (10, 12), tasks="3", episodes=20,
             expert=BBQ_EXPERT, train=("--task-folders", "3=demos-bbq+dagger4", "--task-weights", "3=2", *SHIPPED),
             steps=600, run="run7"),
    *_dagger(5, "run7", 0.0, 0.03, 9000, f"{BEFORE_BBQ},{{work}}/demos-bbq,{{work}}/dagger4", (9, 14), tasks="3",
             episodes=20, expert=BBQ_EXPERT,
             train=("--task-folders", "3=demos-bbq+dagger4+dagger5", "--task-weights", "3=2", *SHIPPED), steps=600,
             run="run8"),
    *_drift_stages("{work}/run8/checkpoint"),
    PAIRS,
    ALIGNED,
    # One folder, three stages: the README's headline pair first, then the ablation pairs and the drifted look.
    Stage("eval", _eval("off,libero"), 60, "the README's closed-loop table: 20 initial states per task, baseline and TTF, paired"),
    Stage("ablation", _eval("pixel-only,attention-only"), 60, "the same episodes with one detector each (the paper's Table 4)"),
    Stage("drift", _eval("off,libero", "--perturb-only", "--perturb", "texture:marked=1"), 70,
          "the same episodes in MuJoCo 3.17's look (its two sRGB textures, under 3.3.2): the drift robustness"),
)


# The OpenVLA-OFT model (docs/oft.md) on all ten libero_object tasks: the five the recipe above leaves out get
# demonstrations of their own (the expert demonstrates them all: 15 of 15 in a check), and the VLA starts from
# the shipped OpenVLA model's weights (the action head and the proprio projector from random weights).
OFT_NEW_TASKS = "0,4,6,7,8"
OFT_DEMOS = "{work}/demos,{work}/demos-bbq,{work}/demos-oft"
OFT_BC_RUN = "oft1"  # behaviour cloning alone
OFT_RUN = "oft2"  # the model that ships: oft1 after a DAgger round on all ten tasks
# The shipped OpenVLA model is this recipe's last run (`ttf-vla recipe --ship`); starting from it saves the 8 h of
# rebuilding it. The OFT model that ships started from run9, which shipped then: `--init {work}/run9/checkpoint`
# after `--until run9` starts from that point of a fresh rebuild.
OFT_INIT = "libero-object-small"


def _oft_eval(settings: str) -> tuple[str, ...]:
    return _closed_loop(OFT_RUN, "0-9", "oft-eval", settings)


def _oft_dagger(driver: str, run: str, seed: int, minutes: tuple[float, float, float]) -> list[Stage]:
    """A DAgger round on all ten tasks for the OFT model: `driver`'s rollouts over the suite's whole step budget
    (the bbq sauce labelled by its deeper-grip expert, as its demonstrations were), then `run` fine-tuned on them."""
    rollouts, bbq = f"dagger-{driver}", f"dagger-{driver}-bbq"
    others = ",".join(str(t) for t in range(10) if t != 3)
    return [
        Stage(rollouts, _rollouts(rollouts, driver, others, 10, 0.3, 0.03, seed, max_steps=0), minutes[0],
              f"rollouts of {driver} (the expert's action on 30% of the steps), labelled by the expert"),
        Stage(bbq, _rollouts(bbq, driver, "3", 10, 0.3, 0.03, seed, BBQ_EXPERT, max_steps=0), minutes[1],
              "the same for the bbq sauce, labelled with its 5 mm deeper grip"),
        Stage(run, _finetune(run, driver, f"{OFT_DEMOS},{{work}}/{rollouts},{{work}}/{bbq}", 800, 400,
                             ("--arch", "oft", "--task-folders", f"3=demos-bbq+{bbq}", "--precision", "bf16")),
              minutes[2], f"fine-tune {driver} on the demonstrations and its rollouts"),
    ]


EMBEDDED_OFT: tuple[Stage, ...] = (
    _demos("1,2,5,9", 70),  # task 3's episodes come from demos-bbq alone
    next(s for s in EMBEDDED if s.name == "demos-bbq"),
    Stage("demos-oft", ("demos", "collect", *EXPERT, "--tasks", OFT_NEW_TASKS, "--episodes", "40", "--noise", "0.1",
                        "--gripper-noise", "0.01", "--out", "{work}/demos-oft"),
          100, "40 expert demonstrations for each of the five other tasks, the same noise"),
    Stage(OFT_BC_RUN, ("train", "--arch", "oft", "--demos", OFT_DEMOS, "--task-folders", "3=demos-bbq", "--out",
                       f"{{work}}/{OFT_BC_RUN}", "--init", OFT_INIT, "--steps", "3000",
                       "--save-every", "250", "--precision", "bf16"),
          280,  # measured in fp32 (5-8 samples/s, with the host's steal time); native bf16 was not measured
          "OpenVLA-OFT on the ten tasks' demonstrations: L1 on 8-step chunks from both cameras and the proprio"),
    # oft1 follows the expert closely on the expert's own states (benchmarks/expert_agreement.py) yet succeeds in
    # 2 of its first 46 episodes: it carries the object past the basket, where no demonstration went.
    *_oft_dagger(OFT_BC_RUN, OFT_RUN, 30000, (42, 7, 87)),
    Stage("oft-eval", _oft_eval("off,libero"), 200, "its closed-loop table: 20 initial states per task, baseline and TTF, paired"),
    Stage("oft-cameras", _oft_eval("libero:cameras=primary,libero:topk_scope=joint"), 200,
          "the same episodes with the per-camera variants: the wrist recomputed every query, one top-k over both cameras"),
)

RECIPES = {"openvla": (EMBEDDED, FINAL_RUN), "oft": (EMBEDDED_OFT, OFT_RUN)}


def stage_names(stages=EMBEDDED) -> list[str]:
    return [s.name for s in stages]


def run_recipe(work: str | Path, stages=EMBEDDED, until: str | None = None, stream: TextIO | None = None,
               max_minutes: float | None = None, precision: str | None = None, start: str | None = None) -> bool:
    """Run the stages in order (each resumes itself) from `start` (default: the first) up to and including
    `until`; the stages before `start` are taken as done (their outputs must be in `work`).

    With `max_minutes`, no stage runs past that time from now: a training stage gets the time left as its
    own --max-minutes (it saves at its next log step after it), any other stage is stopped there (each
    writes its results as they come, so a rerun resumes it). `precision` overrides the training stages'
    (`Stage.argv`). Returns False when time ran out first.
    """
    stream = stream or sys.stderr
    names = stage_names(stages)
    for name in (until, start):
        if name is not None and name not in names:
            raise ValueError(f"unknown stage {name!r}; the recipe's stages: {', '.join(names)}")
    if start is not None and until is not None and names.index(until) < names.index(start):
        raise ValueError(f"stage {until!r} comes before {start!r}: nothing to run")
    if max_minutes is not None and max_minutes <= 0:
        raise ValueError(f"max_minutes must be > 0, got {max_minutes}")
    deadline = None if max_minutes is None else time.monotonic() + 60 * max_minutes
    Path(work).mkdir(parents=True, exist_ok=True)
    for stage in stages[names.index(start) if start is not None else 0:]:
        argv = stage.argv(work, precision)
        left = None if deadline is None else deadline - time.monotonic()
        if left is not None and left <= 0:
            print(f"\n== out of time (--max-minutes {max_minutes}) before stage {stage.name}; rerun the recipe to resume",
                  file=stream, flush=True)
            return False
        training = argv[0] == "train"
        if training and left is not None:
            argv += ["--max-minutes", f"{left / 60:.2f}"]
        print(f"\n== stage {stage.name}: {stage.what} (about {stage.minutes:.0f} min here)\n   ttf-vla {' '.join(argv)}",
              file=stream, flush=True)
        start = time.monotonic()
        code = run_command(cli_command(argv), None if training else left)
        if code is None:
            print(f"== out of time (--max-minutes {max_minutes}) in stage {stage.name}, stopped after "
                  f"{(time.monotonic() - start) / 60:.1f} min; rerun the recipe to resume", file=stream, flush=True)
            return False
        if code != 0:
            raise RuntimeError(f"stage {stage.name} failed (exit {code}); fix the cause and rerun the recipe to resume")
        if training and deadline is not None and time.monotonic() >= deadline:
            print(f"== out of time (--max-minutes {max_minutes}) in stage {stage.name} (its state is saved); rerun the "
                  "recipe to resume", file=stream, flush=True)
            return False
        print(f"== stage {stage.name} done in {(time.monotonic() - start) / 60:.1f} min", file=stream, flush=True)
        if stage.name == until:
            return True
    return True


def recipe_status(work: str | Path, stages=EMBEDDED, precision: str | None = None, stream: TextIO | None = None) -> bool:
    """Print how far each stage is in `work`: a stage whose output folder is missing has not started; any other
    runs its command with `--dry-run`, which checks a resume as the real run would and writes nothing. Returns
    False when a stage's check refused (its message is printed)."""
    stream = stream or sys.stdout
    fine = True
    for stage in stages:
        argv = stage.argv(work, precision)
        out = Path(argv[argv.index("--out") + 1])
        print(f"{stage.name}: {stage.what}", file=stream, flush=True)
        if not out.exists():
            print(f"  not started ({out} does not exist)", file=stream, flush=True)
            continue
        process = stage_process(cli_command(argv, "--dry-run"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        stdout, stderr = process.communicate()
        if process.returncode != 0:
            fine = False
            reason = (stderr.strip().splitlines() or [f"exit {process.returncode}"])[-1]
            print(f"  its resume would be refused: {reason}", file=stream, flush=True)
            continue
        for line in stdout.strip().splitlines():
            print(f"  {line}", file=stream, flush=True)
    return fine


def cli_command(argv: list[str], *extra: str) -> list[str]:
    """The `ttf-vla` command line of a stage, run by this interpreter."""
    return [sys.executable, "-m", "ttf_vla.cli", *argv, *extra]


def stage_process(command: list[str], **popen) -> subprocess.Popen:
    """A stage's process, which dies with the recipe however the recipe dies (its own workers die with it)."""
    return subprocess.Popen(command, preexec_fn=functools.partial(die_with_parent, os.getpid()), **popen)


def run_command(command: list[str], seconds: float | None) -> int | None:
    """A stage's exit code, or None when stopped after `seconds`."""
    process = stage_process(command)
    try:
        return process.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        return None
    except BaseException:  # the recipe interrupted: its stage goes with it
        process.terminate()
        raise


def ship(work: str | Path, assets: str | Path, run: str = FINAL_RUN) -> Path:
    """Copy the final run's checkpoint, train.json and train_log.jsonl into `assets` (replacing it)."""
    source = Path(work) / run
    checkpoint = source / "checkpoint"
    if not (checkpoint / "config.json").is_file() or not (source / "train.json").is_file():
        raise FileNotFoundError(f"{source} holds no finished run (checkpoint/config.json, train.json); run the recipe first")
    assets = Path(assets)
    partial = assets.with_name(assets.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(checkpoint, partial)
    for name in ("train.json", "train_log.jsonl"):
        shutil.copy2(source / name, partial / name)
    shutil.rmtree(assets, ignore_errors=True)
    partial.replace(assets)
    return assets
