"""Turn an evaluation run's `episodes.jsonl` into the summary behind the paper's tables and figures.

The paper compares settings by success rate per suite (Table 1 / Table 4), averaged over suites, with the
fusion rate beside it. Success rates of a few hundred episodes differ by a few points, so a difference
alone says little: every non-baseline setting is compared with the baseline on *paired* episodes (same
suite, task and initial state, hence the same seed), with a 95% confidence interval and an exact p-value.

Conventions, stated once:

- An episode whose `error` is set is neither a success nor a failure: it is counted in `errors` and left
  out of every rate, time and pair (a crash of ours must not pass as a policy failure).
- Success rate = successes / (n - errors). Fusion rate = sum(reused_slots) / sum(total_slots) over the
  non-error episodes, i.e. over all their policy queries with keyframes counting 0 (the paper's rate).
- Paired differences have Newcombe's interval and the exact sign test (`stats.py`).
- Perturbed arms (`--perturb`) and LIBERO-PRO variant suites are compared arm by arm in the robustness
  section (`robustness.py`); the main tables hold the unperturbed base-suite episodes.

Everything here is deterministic: the same episodes give byte-identical `summary.md` / `summary.json`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

from ..envs.suites import is_variant
from ..settings import parse_ttf
from .cells import cell_stats, is_error, paired_stats, success_counts
from .figures import plot_robustness, plot_summary, plot_sweep
from .markdown import format_markdown, suite_name
from .robustness import has_arms, summarize_robustness
from .stats import CI_METHOD, TEST_METHOD
from ..runs.jsonl import read_lines
from ..evaluation.store import episode_key

Episode = dict[str, Any]
SweepRow = tuple[int, Optional[float], Optional[float], int]


_REQUIRED = ("suite", "task", "init_state", "setting", "success")


# ---------------------------------------------------------------------------------------------- reading


def read_episodes(path: str | Path) -> list[dict]:
    """Read a JSONL episode log, tolerating what a killed or resumed run leaves behind.

    A partial last line (the record a killed run was writing) is dropped; a bad line anywhere else raises
    (see `store.read_lines`). When one episode key (suite, task, init_state, setting) appears more than once
    the last record wins, kept at the place of the first, so the order in which settings and suites first
    appear does not change.
    """
    path = Path(path)
    episodes: dict[tuple, Episode] = {}
    for number, record in enumerate(read_lines(path, repair=False), start=1):
        if not isinstance(record, dict):
            raise ValueError(f"{path}: record {number}: expected a JSON object per line, got {type(record).__name__}")
        missing = [field for field in _REQUIRED if field not in record]
        if missing:
            raise ValueError(f"{path}: record {number}: episode lacks field(s) {', '.join(missing)}")
        episodes[episode_key(record)] = record
    return list(episodes.values())


# ---------------------------------------------------------------------------------------------- statistics


def _ordered(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def _setting_configs(episodes: Sequence[Episode]) -> dict[str, dict | None]:
    """Each setting's TTF config as a dict: the first `ttf` dict its episodes carry, else its parsed label."""
    configs: dict[str, dict | None] = {}
    for label in _ordered(str(e["setting"]) for e in episodes):
        recorded = next((e["ttf"] for e in episodes if e["setting"] == label and isinstance(e.get("ttf"), dict)), None)
        if recorded is None:
            try:
                parsed = parse_ttf(label)
            except ValueError:
                parsed = None
            recorded = parsed.to_dict() if parsed is not None else None
        configs[label] = recorded
    return configs


def _find_sweep(episodes: Sequence[Episode]) -> list[tuple[int, list[str]]] | None:
    """The largest group of settings whose TTF configs differ only in `keyframe`, as (K, labels) by K."""
    groups: dict[str, dict[int, list[str]]] = {}
    for label, config in _setting_configs(episodes).items():
        if not config or "keyframe" not in config:
            continue
        rest = json.dumps({k: v for k, v in config.items() if k != "keyframe"}, sort_keys=True)
        groups.setdefault(rest, {}).setdefault(int(config["keyframe"]), []).append(label)
    best = max(groups.values(), key=len, default={})  # ties: the group seen first
    if len(best) < 2:
        return None
    return sorted(best.items())


def _sweep_table(episodes: Sequence[Episode], confidence: float = 0.95) -> dict | None:
    sweep = _find_sweep(episodes)
    if sweep is None:
        return None
    suites = _ordered(str(e["suite"]) for e in episodes)
    table: dict[str, list[list]] = {}
    for suite in suites:
        rows = []
        for k, labels in sweep:
            cell = cell_stats([e for e in episodes if e["suite"] == suite and e["setting"] in labels], confidence)
            if cell["n"]:
                rows.append([k, cell["success_rate"], cell["fusion_rate"], cell["scored"]])
        if rows:
            table[suite] = rows
    return {"settings": [[k, labels] for k, labels in sweep], "suites": table}


def summarize(episodes: Sequence[Episode], baseline: str = "off", confidence: float = 0.95) -> dict:
    """Per-cell rates, per-setting averages and paired comparisons with the baseline (JSON-serialisable).

    Settings and suites keep the order in which they first appear. The per-setting `average` is the mean
    of its suite success rates, like the paper's Avg column. Comparisons are left empty when the baseline
    setting is absent.
    """
    all_episodes = list(episodes)
    settings = _ordered(str(e["setting"]) for e in all_episodes)
    # The main tables hold the unperturbed base suites; perturbed arms and LIBERO-PRO variants (when a
    # base suite ran too) are the robustness section's, compared there arm by arm.
    episodes = [e for e in all_episodes if not e.get("perturb")]
    if any(not is_variant(str(e["suite"])) for e in episodes):
        episodes = [e for e in episodes if not is_variant(str(e["suite"]))]
    suites = _ordered(str(e["suite"]) for e in episodes)
    by_cell: dict[tuple[str, str], list[Episode]] = {}
    for episode in episodes:
        by_cell.setdefault((str(episode["setting"]), str(episode["suite"])), []).append(episode)

    cells = {
        setting: {suite: cell_stats(by_cell[setting, suite], confidence) for suite in suites if (setting, suite) in by_cell}
        for setting in settings
    }
    average = {}
    timing = {}
    for setting in settings:
        rates = [c["success_rate"] for c in cells[setting].values() if c["success_rate"] is not None]
        pooled = cell_stats([e for e in episodes if e["setting"] == setting], confidence)
        average[setting] = {
            "success_rate": sum(rates) / len(rates) if rates else None,
            "suites": len(rates),
            "all_suites": len(rates) == len(suites),
            "fusion_rate": pooled["fusion_rate"],
        }
        # Times come from the clean base suites; a run without them (--perturb-only) is timed over its arms.
        pooled_times = pooled if episodes else cell_stats([e for e in all_episodes if e["setting"] == setting], confidence)
        timing[setting] = {
            key: pooled_times[key]
            for key in ("policy_ms_per_step", "policy_gflops_per_step", "policy_step_tail_ms", "env_ms_per_step", "mean_steps", "mean_episode_s",
                        "mean_queries", "policy_ms_per_query")
        }

    tasks = _ordered(f"{e['suite']}/{e['task']}" for e in episodes)
    per_task = {
        setting: success_counts([e for e in episodes if e["setting"] == setting], key=lambda e: f"{e['suite']}/{e['task']}")
        for setting in settings
    }

    baseline_present = baseline in settings
    comparisons = {}
    if baseline_present:
        for setting in settings:
            if setting == baseline:
                continue
            per_suite = {
                suite: paired_stats(by_cell.get((setting, suite), []), by_cell.get((baseline, suite), []), confidence)
                for suite in cells[setting]
            }
            everything = paired_stats(
                [e for e in episodes if e["setting"] == setting],
                [e for e in episodes if e["setting"] == baseline],
                confidence,
            )
            comparisons[setting] = {"all": everything, "suites": per_suite}

    errors = [
        {
            "suite": e["suite"],
            "task": e["task"],
            "init_state": e["init_state"],
            "setting": e["setting"],
            **({"perturb": e["perturb"]} if e.get("perturb") else {}),
            "error": str(e["error"]),
        }
        for e in all_episodes
        if is_error(e)
    ]
    robustness = (
        summarize_robustness(all_episodes, settings, baseline, confidence, suite_name) if has_arms(all_episodes) else None
    )
    return {
        "episodes": len(all_episodes),
        "simulator": _simulator(all_episodes),
        "errors": len(errors),
        "error_episodes": errors,
        "settings": settings,
        "suites": suites,
        "suites_run": _ordered(str(e["suite"]) for e in all_episodes),  # the main tables' and the arms'
        "baseline": baseline,
        "baseline_present": baseline_present,
        "configs": _setting_configs(all_episodes),  # per setting, whatever the arm: a perturb-only run has them too
        "cells": cells,
        "tasks": tasks,
        "per_task": per_task,  # setting -> "suite/task" -> [successes, scored episodes]
        "average": average,
        "timing": timing,
        "timing_scope": "clean" if episodes else "arms",  # arms: no clean base-suite episode, timed over the arms
        "comparisons": comparisons,
        "keyframe_sweep": _sweep_table(episodes, confidence),
        "robustness": robustness,
        "methods": {
            "confidence": confidence,
            "ci": CI_METHOD,
            "test": TEST_METHOD,
            "success_rate": "successes / (episodes - errors)",
            "fusion_rate": "sum(reused_slots) / sum(total_slots) over the non-error episodes' policy queries",
            "pairs": "same (suite, task, init_state), both episodes without error",
        },
    }


def _simulator(episodes: Sequence[Episode]) -> dict:
    """The simulator stacks the episodes ran on and how they drift from the benchmark's (envs.simulator)."""
    from ..envs.simulator import stack_drift

    stacks = {json.dumps(e.get("simulator"), sort_keys=True) for e in episodes}
    drift = sorted({phrase for stack in stacks for phrase in stack_drift(json.loads(stack))})
    return {"stacks": [json.loads(stack) for stack in sorted(stacks)], "drift": drift}


# ---------------------------------------------------------------------------------------------- writing


def _in_plan_order(episodes: list[dict], run: dict | None) -> list[dict]:
    """Suites and settings in the order the run named them, not the order parallel workers finished in."""
    if not run:
        return episodes
    from ..envs.perturb import parse_perturbation_list
    from ..settings import parse_setting_list

    try:
        settings = [label for label, _ in parse_setting_list(",".join(run.get("settings") or []))]
    except ValueError:
        settings = []
    suites = list(run.get("suites") or [])
    try:
        arms = [p.label for p in parse_perturbation_list(",".join(run["perturb"]))] if run.get("perturb") else []
    except ValueError:
        arms = []

    def rank(names: list, name) -> int:
        return names.index(name) if name in names else len(names)

    def arm_rank(perturb: str) -> int:
        # Clean first; run.json records the latest invocation, so arms it does not name came from earlier
        # invocations in the same folder and go before its own, which keep its order.
        if not perturb:
            return 0
        return 2 + arms.index(perturb) if perturb in arms else 1

    return sorted(episodes, key=lambda e: (rank(suites, e["suite"]), arm_rank(e.get("perturb") or ""), rank(settings, e["setting"])))


def write_report(out_dir: str | Path, baseline: str = "off") -> dict:
    """Write `summary.md`, `summary.json`, `summary.png` (and `keyframe_sweep.png`, `robustness.png`) next to
    the episodes.

    The text files are written before any figure, so a missing matplotlib still leaves the tables behind
    (and then raises, saying which extra to install). Returns the summary with a `paths` entry.
    """
    out_dir = Path(out_dir)
    episodes_path = out_dir / "episodes.jsonl"
    if not episodes_path.is_file():
        raise FileNotFoundError(f"no episode log at {episodes_path}: run `ttf-vla eval ... --out {out_dir}` first")
    run_path = out_dir / "run.json"
    run = None
    if run_path.is_file():
        try:
            run = json.loads(run_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            pass
    summary = summarize(_in_plan_order(read_episodes(episodes_path), run), baseline=baseline)
    if run_path.is_file():
        summary["run"] = run
    paths: dict[str, str | None] = {
        "markdown": str(out_dir / "summary.md"),
        "json": str(out_dir / "summary.json"),
        "figure": None,
        "keyframe_figure": None,
        "robustness_figure": None,
    }
    (out_dir / "summary.md").write_text(format_markdown(summary), encoding="utf-8")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    if summary["settings"] and summary["suites"]:
        plot_summary(summary, out_dir / "summary.png")
        paths["figure"] = str(out_dir / "summary.png")
        if summary["keyframe_sweep"]:
            plot_sweep(summary, out_dir / "keyframe_sweep.png")
            paths["keyframe_figure"] = str(out_dir / "keyframe_sweep.png")
    if summary["robustness"] and summary["robustness"]["curves"]:
        plot_robustness(summary, out_dir / "robustness.png")
        paths["robustness_figure"] = str(out_dir / "robustness.png")
    return {**summary, "paths": paths}
