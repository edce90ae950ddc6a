"""Words or scene: a LIBERO-PRO variant's scenes run with the base suite's instruction (a diagnostic).

    MUJOCO_GL=egl .venv/bin/python benchmarks/variant_instruction.py --suite libero_object_lan --tasks 2,3,5,9 \
        --trials 10 --against results/robustness-study/episodes.jsonl --out DIR

A variant such as `libero_object_lan` changes the instruction and also brings initial states of its own, so
a failure there may come from either. This runs the variant's episodes (its scenes, its initial states, the
harness's episode function and seed) with the instruction of the base suite's task of the same name, and
pairs each with the episode of the variant's own wording: from `--against` (an `eval libero` run's
episodes, unperturbed lines of the same suite and setting) or, without it, run here too. It prints the
success of both per task and the pairs won and lost with the exact sign test. Episode lines are written to
`DIR/episodes.jsonl` as they finish (with `instruction_source`: `base` or `own`); a rerun resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ttf_vla.models.defaults import DEFAULT_CHECKPOINT
from ttf_vla.envs.libero import LiberoEnv
from ttf_vla.envs.tasks import max_steps, suite_tasks, unnorm_key_for_suite
from ttf_vla.envs.suites import base_suite, is_variant
from ttf_vla.reporting.cells import paired_stats
from ttf_vla.evaluation.episode import EpisodeSpec, ModelSource, WorkerContext, run_episode
from ttf_vla.runs.jsonl import append_line, read_lines


def base_wording(suite: str) -> dict[int, str]:
    """Per task index of the variant: the instruction of the base suite's task of the same name."""
    base = {task.name: task.instruction for task in suite_tasks(base_suite(suite))}
    variant = suite_tasks(suite)
    missing = [task.name for task in variant if task.name not in base]
    if missing:
        raise SystemExit(f"{suite} has tasks that {base_suite(suite)} lacks ({', '.join(missing)}): no base wording to use")
    return {task.index: base[task.name] for task in variant}


class WordedEnv:
    """A LiberoEnv whose instruction is replaced; everything else is the env's."""

    def __init__(self, env: LiberoEnv, instruction: str):
        self._env, self._instruction = env, instruction

    def __getattr__(self, name: str):
        return getattr(self._env, name)

    @property
    def instruction(self) -> str:
        return self._instruction


class WordedFactory:
    """The harness's env factory (`make_env`), with the instructions (per task index) that `instructions`
    holds, if any."""

    def __init__(self, make_env=LiberoEnv):
        self.make_env = make_env
        self.instructions: dict[int, str] | None = None

    def __call__(self, suite: str, task: int, resolution: int, **cameras):
        env = self.make_env(suite, task, resolution=resolution, **cameras)
        return env if self.instructions is None else WordedEnv(env, self.instructions[task])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", required=True, help="a LIBERO-PRO variant with the base suite's task names (libero_object_lan)")
    parser.add_argument("--tasks", default="2,3,5,9")
    parser.add_argument("--trials", type=int, default=10, help="initial states 0..trials-1 of each task")
    parser.add_argument("--setting", default="off", help="the TTF setting (off, libero, ...)")
    parser.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    parser.add_argument("--against", type=Path, help="an eval libero episodes.jsonl holding the variant's own-wording episodes")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    if not is_variant(args.suite):
        raise SystemExit(f"--suite {args.suite!r} is not a variant of a base suite; it has no other wording to compare")
    tasks = [int(t) for t in args.tasks.split(",")]
    wording = base_wording(args.suite)
    source = ModelSource(args.checkpoint)
    words = {"base": wording}
    plain = {}  # the variant's own wording from an earlier run, keyed like ours
    if args.against:
        for line in read_lines(args.against, repair=False):
            if line["suite"] == args.suite and line["setting"] == args.setting and not line.get("perturb") and not line.get("error"):
                plain[(line["task"], line["init_state"])] = line
    else:
        words["own"] = None  # the env's own instruction

    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "episodes.jsonl"
    done = {(e["instruction_source"], e["task"], e["init_state"]): e  # this setting's episodes; errors run again
            for e in read_lines(path) if e["setting"] == args.setting and e["suite"] == args.suite and not e["error"]}
    worded = WordedFactory()
    context = None  # loaded at the first episode left to run
    for source_name, instructions in words.items():
        for task in tasks:
            for init in range(args.trials):
                if (source_name, task, init) in done:
                    continue
                if context is None:
                    context = WorkerContext(source, env_factory=worded)
                    unnorm = unnorm_key_for_suite(context.checkpoint.norm_stats, args.suite)
                if worded.instructions is not instructions:  # another wording: the env is rebuilt with it
                    worded.instructions = instructions
                    context.close_env()
                spec = EpisodeSpec(args.suite, task, init, args.setting, max_steps(args.suite), unnorm)
                line = {**run_episode(spec, context), "instruction_source": source_name}
                append_line(path, line)
                done[(source_name, task, init)] = line
                print(f"{source_name:4s} task {task} init {init}: success {line['success']} in {line['steps']} steps"
                      f" ({line['instruction']!r}){' error: ' + line['error'] if line['error'] else ''}", flush=True)
    if context is not None:
        context.close()

    own = {(t, i): e for (s, t, i), e in done.items() if s == "own"} or plain
    planned = {(task, init) for task in tasks for init in range(args.trials)}
    base_lines = [e for (s, t, i), e in done.items() if s == "base" and (t, i) in planned]
    own_lines = [e for key, e in own.items() if key in planned]
    print(f"\n{args.suite}, setting {args.setting}: success with the base wording / with its own, per task")
    for task in tasks:
        pairs = paired_stats([e for e in base_lines if e["task"] == task], [e for e in own_lines if e["task"] == task], 0.95)
        b, o = pairs["both_success"] + pairs["setting_only"], pairs["both_success"] + pairs["baseline_only"]
        print(f"  task {task}: {b}/{pairs['pairs']} against {o}/{pairs['pairs']}  ({wording[task]!r})")
    total = paired_stats(base_lines, own_lines, 0.95)
    print(f"pairs where only the base wording succeeds: {total['setting_only']}, only its own: {total['baseline_only']}; "
          f"sign test p = {total['p_value'] if total['pairs'] else 1.0:.2g}")


if __name__ == "__main__":
    main()
