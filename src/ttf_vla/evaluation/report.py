"""Turn an evaluation run's `episodes.jsonl` into the paper's tables, paired statistics and figures.

The paper compares settings by success rate per suite (Table 1 / Table 4), averaged over suites, with the
fusion rate beside it. Success rates of a few hundred episodes differ by a few points, so a difference
alone says little: every non-baseline setting is compared with the baseline on *paired* episodes (same
suite, task and initial state, hence the same seed), with a 95% confidence interval and an exact p-value.

Conventions, stated once:

- An episode whose `error` is set is neither a success nor a failure: it is counted in `errors` and left
  out of every rate, time and pair (SPEC section 6: an exception must not pass as a failure).
- Success rate = successes / (n - errors). Fusion rate = sum(reused_slots) / sum(total_slots) over the
  non-error episodes, i.e. over all their policy queries with keyframes counting 0 (SPEC section 4).
- The confidence interval of a paired difference is Newcombe's hybrid score interval for paired
  proportions (Newcombe 1998, Stat Med 17:2635, method 10: Wilson intervals of the two margins combined
  with the phi correlation of the 2x2 table). Unlike the Wald interval it stays inside [-1, 1] and does not
  collapse to a point when all pairs agree.
- The p-value is the exact two-sided sign test on the discordant pairs (McNemar's exact test):
  2 * P(X <= min(b, c)), X ~ Binomial(b + c, 1/2), capped at 1, computed with integers.

Everything here is deterministic: the same episodes give byte-identical `summary.md` / `summary.json`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from statistics import NormalDist
from typing import Any, Iterable, Optional, Sequence

from ..settings import parse_ttf
from .store import episode_key, read_lines

Episode = dict[str, Any]
SweepRow = tuple[int, Optional[float], Optional[float], int]

CI_METHOD = "Newcombe hybrid score interval for paired proportions (Newcombe 1998, method 10)"
TEST_METHOD = "exact two-sided sign test on discordant pairs (McNemar exact, binomial p = 1/2)"
MATPLOTLIB_HINT = "pip install 'ttf-vla[libero]'"

_REQUIRED = ("suite", "task", "init_state", "setting", "success")
# The paper's column names for the four LIBERO suites; any other suite keeps its own name.
_SUITE_NAMES = {"libero_object": "Object", "libero_spatial": "Spatial", "libero_goal": "Goal", "libero_10": "Long"}
_ERRORS_LISTED = 5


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


def _is_error(episode: Episode) -> bool:
    return episode.get("error") not in (None, "")


def _ordered(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """Wilson score interval of a proportion: sensible at 0% and 100%, where the Wald interval is not."""
    if n <= 0:
        return None
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends, free of rounding
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def sign_test_p(wins: int, losses: int) -> float:
    """Exact two-sided sign test (McNemar exact) on discordant pairs; integer arithmetic, no scipy."""
    m = wins + losses
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(wins, losses) + 1))
    return min(1.0, 2 * tail / 2**m)


def newcombe_paired_interval(
    both: int, only_a: int, only_b: int, neither: int, confidence: float = 0.95
) -> tuple[float, float] | None:
    """Newcombe's (1998, method 10) interval for p_a - p_b from a paired 2x2 table.

    `only_a` counts pairs where A succeeded and B failed. The Wilson intervals of the two marginal rates are
    combined with the (continuity-corrected) phi correlation of the table.
    """
    n = both + only_a + only_b + neither
    if n <= 0:
        return None
    a_successes, b_successes = both + only_a, both + only_b
    p_a, p_b = a_successes / n, b_successes / n
    low_a, high_a = wilson_interval(a_successes, n, confidence)
    low_b, high_b = wilson_interval(b_successes, n, confidence)
    margins = (both + only_a) * (only_b + neither) * (both + only_b) * (only_a + neither)
    phi = 0.0
    if margins > 0:
        cross = both * neither - only_a * only_b
        if cross > n / 2:
            phi = (cross - n / 2) / math.sqrt(margins)
        elif cross < 0:
            phi = cross / math.sqrt(margins)
    difference = p_a - p_b
    down = (p_a - low_a) ** 2 + (high_b - p_b) ** 2 - 2 * phi * (p_a - low_a) * (high_b - p_b)
    up = (p_b - low_b) ** 2 + (high_a - p_a) ** 2 - 2 * phi * (p_b - low_b) * (high_a - p_a)
    return max(-1.0, difference - math.sqrt(max(0.0, down))), min(1.0, difference + math.sqrt(max(0.0, up)))


def _cell(episodes: Sequence[Episode], confidence: float) -> dict:
    """Counts, rates and per-step times of one (suite, setting) cell."""
    scored = [e for e in episodes if not _is_error(e)]
    successes = sum(1 for e in scored if bool(e["success"]))
    reused = sum(int(e.get("reused_slots") or 0) for e in scored)
    total = sum(int(e.get("total_slots") or 0) for e in scored)
    steps = sum(int(e.get("steps") or 0) for e in scored)
    policy_ms = sum(float(e.get("policy_ms") or 0.0) for e in scored)
    env_ms = sum(float(e.get("env_ms") or 0.0) for e in scored)
    interval = wilson_interval(successes, len(scored), confidence)
    return {
        "n": len(episodes),
        "scored": len(scored),
        "successes": successes,
        "failures": len(scored) - successes,
        "errors": len(episodes) - len(scored),
        "success_rate": successes / len(scored) if scored else None,
        "success_ci": list(interval) if interval else None,
        "fusion_rate": reused / total if total else None,
        "reused_slots": reused,
        "total_slots": total,
        "mean_steps": steps / len(scored) if scored else None,
        "steps": steps,
        "policy_ms_per_step": policy_ms / steps if steps else None,
        "env_ms_per_step": env_ms / steps if steps else None,
        "mean_episode_s": sum(float(e.get("episode_s") or 0.0) for e in scored) / len(scored) if scored else None,
    }


def _paired(setting: Sequence[Episode], baseline: Sequence[Episode], confidence: float) -> dict:
    """Compare a setting with the baseline on pairs (same suite, task, init_state), both without error."""
    base = {(e["suite"], e["task"], e["init_state"]): e for e in baseline if not _is_error(e)}
    both = only_setting = only_baseline = neither = unpaired = 0
    for episode in setting:
        if _is_error(episode):
            continue
        partner = base.get((episode["suite"], episode["task"], episode["init_state"]))
        if partner is None:
            unpaired += 1
            continue
        won, base_won = bool(episode["success"]), bool(partner["success"])
        both += won and base_won
        only_setting += won and not base_won
        only_baseline += base_won and not won
        neither += not won and not base_won
    pairs = both + only_setting + only_baseline + neither
    interval = newcombe_paired_interval(both, only_setting, only_baseline, neither, confidence)
    return {
        "pairs": pairs,
        "both_success": both,
        "setting_only": only_setting,
        "baseline_only": only_baseline,
        "both_fail": neither,
        "unpaired": unpaired,
        "setting_rate": (both + only_setting) / pairs if pairs else None,
        "baseline_rate": (both + only_baseline) / pairs if pairs else None,
        "difference": (only_setting - only_baseline) / pairs if pairs else None,
        "ci": list(interval) if interval else None,
        "p_value": sign_test_p(only_setting, only_baseline) if pairs else None,
    }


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
            cell = _cell([e for e in episodes if e["suite"] == suite and e["setting"] in labels], confidence)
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
    settings = _ordered(str(e["setting"]) for e in episodes)
    suites = _ordered(str(e["suite"]) for e in episodes)
    by_cell: dict[tuple[str, str], list[Episode]] = {}
    for episode in episodes:
        by_cell.setdefault((str(episode["setting"]), str(episode["suite"])), []).append(episode)

    cells = {
        setting: {suite: _cell(by_cell[setting, suite], confidence) for suite in suites if (setting, suite) in by_cell}
        for setting in settings
    }
    average = {}
    timing = {}
    for setting in settings:
        rates = [c["success_rate"] for c in cells[setting].values() if c["success_rate"] is not None]
        pooled = _cell([e for e in episodes if e["setting"] == setting], confidence)
        average[setting] = {
            "success_rate": sum(rates) / len(rates) if rates else None,
            "suites": len(rates),
            "all_suites": len(rates) == len(suites),
            "fusion_rate": pooled["fusion_rate"],
        }
        timing[setting] = {
            key: pooled[key] for key in ("policy_ms_per_step", "env_ms_per_step", "mean_steps", "mean_episode_s")
        }

    baseline_present = baseline in settings
    comparisons = {}
    if baseline_present:
        for setting in settings:
            if setting == baseline:
                continue
            per_suite = {
                suite: _paired(by_cell.get((setting, suite), []), by_cell.get((baseline, suite), []), confidence)
                for suite in cells[setting]
            }
            everything = _paired(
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
            "error": str(e["error"]),
        }
        for e in episodes
        if _is_error(e)
    ]
    return {
        "episodes": len(episodes),
        "simulator": _simulator(episodes),
        "errors": len(errors),
        "error_episodes": errors,
        "settings": settings,
        "suites": suites,
        "baseline": baseline,
        "baseline_present": baseline_present,
        "configs": _setting_configs(episodes),
        "cells": cells,
        "average": average,
        "timing": timing,
        "comparisons": comparisons,
        "keyframe_sweep": _sweep_table(episodes, confidence),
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


# ---------------------------------------------------------------------------------------------- markdown


def _suite_name(suite: str) -> str:
    return _SUITE_NAMES.get(suite, suite)


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _pp(value: float) -> str:
    return f"{100 * value:+.1f}"


def _p(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.1e}" if value < 0.001 else f"{value:.3f}"


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def _row(values: Iterable[str]) -> str:
    return "| " + " | ".join(values) + " |"


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    return [_row(header), _row("---" for _ in header), *(_row(r) for r in rows)]


def format_markdown(summary: dict) -> str:
    """Render a summary like the paper's Table 1 / Table 4, then timing and, if present, the K sweep."""
    settings, suites = summary["settings"], summary["suites"]
    cells, configs = summary["cells"], summary["configs"]
    lines = ["# TTF evaluation", ""]
    if not settings:
        return "\n".join([*lines, "No finished episodes.", ""])
    drift = summary.get("simulator", {}).get("drift", [])
    mark = [f"**Simulator drift: {'; '.join(drift)}.** Not the LIBERO benchmark's simulator: these figures do not "
            "compare with published ones (docs/simulator.md).", ""] if drift else []

    def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
        return [*mark, *_table(header, rows)]

    lines += [
        f"{summary['episodes']} episodes; settings: {', '.join(f'`{s}`' for s in settings)}; "
        f"suites: {', '.join(suites)}.",
        "",
    ]
    if summary["errors"]:
        listed = [
            f"{e['suite']} task {e['task']} init {e['init_state']} `{e['setting']}` ({e['error'][:120]})"
            for e in summary["error_episodes"][:_ERRORS_LISTED]
        ]
        more = summary["errors"] - len(listed)
        noun = "episode" if summary["errors"] == 1 else "episodes"
        lines += [
            f"**{summary['errors']} {noun} errored** (not counted as failures): "
            + "; ".join(listed)
            + (f"; and {more} more (see summary.json)." if more else "."),
            "",
        ]

    sizes = {c["n"] for per_suite in cells.values() for c in per_suite.values()}
    complete = all(suite in cells[s] for s in settings for suite in suites)
    uniform = len(sizes) == 1 and complete
    if uniform:
        lines += [f"Each cell: {sizes.pop()} episodes.", ""]

    def success_text(cell: dict | None) -> str:
        if cell is None:
            return "-"
        extras = [] if uniform else [f"n={cell['scored']}"]
        if cell["errors"]:
            extras.append(f"{cell['errors']} err")
        return _pct(cell["success_rate"]) + (f" ({', '.join(extras)})" if extras else "")

    multi = len(suites) > 1
    baseline = summary["baseline"]
    compare = summary["baseline_present"] and bool(summary["comparisons"])
    header = ["setting", *(f"{_suite_name(s)} %" for s in suites)]
    header += ["Avg %"] if multi else []
    header += [f"fusion {_suite_name(s)} %" if multi else "fusion %" for s in suites]
    if compare:
        header += [f"Δ vs `{baseline}` pp [95% CI]", "pairs (+/-)", "p"]
    rows = []
    for setting in settings:
        row = [f"`{setting}`", *(success_text(cells[setting].get(s)) for s in suites)]
        if multi:
            avg = summary["average"][setting]
            text = _pct(avg["success_rate"])
            row.append(text if avg["all_suites"] else f"{text} ({avg['suites']}/{len(suites)} suites)")
        for suite in suites:
            cell = cells[setting].get(suite)
            row.append("-" if cell is None or configs.get(setting) is None else _pct(cell["fusion_rate"]))
        if compare:
            comparison = summary["comparisons"].get(setting)
            if comparison is None or not comparison["all"]["pairs"]:
                row += ["(baseline)" if setting == baseline else "no pairs", "-", "-"]
            else:
                c = comparison["all"]
                low, high = c["ci"]
                row += [
                    f"{_pp(c['difference'])} [{_pp(low)}, {_pp(high)}]",
                    f"{c['pairs']} (+{c['setting_only']}/-{c['baseline_only']})",
                    _p(c["p_value"]),
                ]
        rows.append(row)
    lines += table(header, rows)
    lines.append("")
    notes = [
        "Success % = successes / (episodes - errors). Fusion % = reused / total visual-token slots over all "
        "policy queries (keyframes count 0).",
    ]
    if multi:
        notes.append("Avg = mean of the suite success rates.")
    if compare:
        notes.append(
            f"Δ = paired difference with `{baseline}` over episodes of the same suite, task and initial state, "
            f"both without error; +/- = pairs won / lost; CI: {CI_METHOD}; p: {TEST_METHOD}."
        )
    elif not summary["baseline_present"]:
        notes.append(f"Baseline `{baseline}` is absent: no paired comparison.")
    lines += [" ".join(notes), ""]

    if compare and multi:
        per_rows = []
        for setting, comparison in summary["comparisons"].items():
            for suite, c in comparison["suites"].items():
                if not c["pairs"]:
                    per_rows.append([f"`{setting}`", _suite_name(suite), "0", "-", "-", "-", "-", "-"])
                    continue
                low, high = c["ci"]
                per_rows.append([
                    f"`{setting}`",
                    _suite_name(suite),
                    str(c["pairs"]),
                    _pct(c["baseline_rate"]),
                    _pct(c["setting_rate"]),
                    f"{_pp(c['difference'])} [{_pp(low)}, {_pp(high)}]",
                    f"+{c['setting_only']}/-{c['baseline_only']}",
                    _p(c["p_value"]),
                ])
        lines += ["## Paired comparison per suite", ""]
        lines += table(
            ["setting", "suite", "pairs", f"`{baseline}` %", "setting %", "Δ pp [95% CI]", "+/-", "p"], per_rows
        )
        lines.append("")

    lines += ["## Timing", ""]
    base_policy = summary["timing"].get(baseline, {}).get("policy_ms_per_step") if summary["baseline_present"] else None
    timing_header = ["setting", "policy ms/step", "env ms/step", "mean steps", "episode s"]
    if base_policy:
        timing_header.append(f"policy / `{baseline}`")
    timing_rows = []
    for setting in settings:
        t = summary["timing"][setting]
        row = [f"`{setting}`", _ms(t["policy_ms_per_step"]), _ms(t["env_ms_per_step"]), _ms(t["mean_steps"])]
        row.append("-" if t["mean_episode_s"] is None else f"{t['mean_episode_s']:.2f}")
        if base_policy:
            policy = t["policy_ms_per_step"]
            row.append("-" if policy is None else f"{policy / base_policy:.3f}")
        timing_rows.append(row)
    lines += table(timing_header, timing_rows)
    lines += ["", "Per step = summed over the scored episodes, divided by their policy steps.", ""]

    sweep = summary.get("keyframe_sweep")
    if sweep:
        labels = {k: names for k, names in sweep["settings"]}
        sweep_suites = list(sweep["suites"])
        by_suite = {suite: {row[0]: row for row in rows} for suite, rows in sweep["suites"].items()}
        header = ["K", "settings"]
        header += [f"{_suite_name(s)} % (n)" if len(sweep_suites) > 1 else "success % (n)" for s in sweep_suites]
        header += [f"fusion {_suite_name(s)} %" if len(sweep_suites) > 1 else "fusion %" for s in sweep_suites]
        sweep_rows = []
        for k in sorted(labels):
            row = [str(k), ", ".join(f"`{name}`" for name in labels[k])]
            for suite in sweep_suites:
                entry = by_suite[suite].get(k)
                row.append("-" if entry is None else f"{_pct(entry[1])} ({entry[3]})")
            for suite in sweep_suites:
                entry = by_suite[suite].get(k)
                row.append("-" if entry is None else _pct(entry[2]))
            sweep_rows.append(row)
        lines += ["## Keyframe sweep", ""]
        lines += table(header, sweep_rows)
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- figures


def _figure_class():
    """matplotlib's Figure, imported only when a figure is drawn (it is an optional dependency).

    Figures are built on `matplotlib.figure.Figure`, which renders with Agg on `savefig` and never touches
    pyplot's global backend or figure registry, so a caller's interactive session is left alone.
    """
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError(
            f"drawing the report figures needs matplotlib, which is not installed: {MATPLOTLIB_HINT}"
        ) from exc
    return Figure


def _drift_title(summary: dict) -> str:
    return "\nSIMULATOR DRIFT: " + "; ".join(summary["simulator"]["drift"]) if summary.get("simulator", {}).get("drift") else ""


def _plot_summary(summary: dict, path: Path) -> None:
    """Grouped bars of success per suite and setting (with Wilson 95% error bars), fusion rate beside."""
    Figure = _figure_class()
    settings, suites = summary["settings"], summary["suites"]
    groups = [*suites, "Avg"] if len(suites) > 1 else list(suites)
    names = [_suite_name(s) for s in suites] + (["Avg"] if len(suites) > 1 else [])
    fused = [s for s in settings if summary["configs"].get(s) is not None]
    width = 0.8 / max(1, len(settings))
    figure = Figure(figsize=(max(6.0, 1.6 * len(groups) + (3 if fused else 1)), 4.2), layout="constrained")
    if fused:
        success_axes, fusion_axes = figure.subplots(1, 2, width_ratios=[2, 1])
    else:
        success_axes, fusion_axes = figure.subplots(), None
    for index, setting in enumerate(settings):
        heights, bars = [], []
        for group in groups:
            if group == "Avg" and group not in suites:
                value, interval = summary["average"][setting]["success_rate"], None
            else:
                cell = summary["cells"][setting].get(group)
                value = cell["success_rate"] if cell else None
                interval = cell["success_ci"] if cell else None
            heights.append(100 * value if value is not None else math.nan)
            bars.append((100 * value, 100 * interval[0], 100 * interval[1]) if interval and value is not None else None)
        x = [g + (index - (len(settings) - 1) / 2) * width for g in range(len(groups))]
        success_axes.bar(x, heights, width, label=setting, color=f"C{index}")
        marked = [(position, bar) for position, bar in zip(x, bars) if bar is not None]
        if marked:
            success_axes.errorbar(
                [position for position, _ in marked],
                [bar[0] for _, bar in marked],
                yerr=[[bar[0] - bar[1] for _, bar in marked], [bar[2] - bar[0] for _, bar in marked]],
                fmt="none",
                ecolor="black",
                elinewidth=0.8,
                capsize=2,
            )
    success_axes.set_xticks(range(len(groups)), names)
    success_axes.set_ylabel("success %")
    success_axes.set_ylim(0, 105)
    success_axes.set_title("Success rate (95% Wilson interval)" + _drift_title(summary))
    figure.legend(loc="outside lower center", ncols=min(len(settings), 4), fontsize="small")
    if fused:
        fusion_width = 0.8 / len(fused)
        for index, setting in enumerate(fused):
            values = []
            for suite in suites:
                cell = summary["cells"][setting].get(suite)
                rate = cell["fusion_rate"] if cell else None
                values.append(100 * rate if rate is not None else math.nan)
            x = [g + (index - (len(fused) - 1) / 2) * fusion_width for g in range(len(suites))]
            color = f"C{settings.index(setting)}"
            fusion_axes.bar(x, values, fusion_width, label=setting, color=color)
        fusion_axes.set_xticks(range(len(suites)), [_suite_name(s) for s in suites])
        fusion_axes.set_ylabel("fusion rate %")
        fusion_axes.set_ylim(0, 100)
        fusion_axes.set_title("Reused token slots")
    figure.savefig(path, dpi=120)


def _plot_sweep(summary: dict, path: Path) -> None:
    """Success and fusion rate against K, per suite, like the paper's keyframe figure."""
    Figure = _figure_class()
    sweep = summary["keyframe_sweep"]
    figure = Figure(figsize=(6.4, 4.2), layout="constrained")
    success_axes = figure.subplots()
    fusion_axes = success_axes.twinx()
    all_k = [k for k, _ in sweep["settings"]]
    for index, (suite, rows) in enumerate(sweep["suites"].items()):
        ks = [row[0] for row in rows]
        success = [100 * row[1] if row[1] is not None else math.nan for row in rows]
        fusion = [100 * row[2] if row[2] is not None else math.nan for row in rows]
        success_axes.plot(ks, success, "o-", color=f"C{index}", label=f"{_suite_name(suite)} success")
        fusion_axes.plot(ks, fusion, "s--", color=f"C{index}", alpha=0.6, label=f"{_suite_name(suite)} fusion")
    if max(all_k) - min(all_k) > 20:
        success_axes.set_xscale("log")
    success_axes.set_xticks(all_k, [str(k) for k in all_k])
    success_axes.minorticks_off()
    success_axes.set_xlabel("keyframe interval K")
    success_axes.set_ylabel("success % (solid)")
    fusion_axes.set_ylabel("fusion rate % (dashed)")
    success_axes.set_ylim(0, 105)
    fusion_axes.set_ylim(0, 100)
    handles = success_axes.get_legend_handles_labels()
    more = fusion_axes.get_legend_handles_labels()
    success_axes.legend(handles[0] + more[0], handles[1] + more[1], fontsize="small", loc="lower left")
    success_axes.set_title("Keyframe sweep" + _drift_title(summary))
    figure.savefig(path, dpi=120)


# ---------------------------------------------------------------------------------------------- writing


def _in_plan_order(episodes: list[dict], run: dict | None) -> list[dict]:
    """Suites and settings in the order the run named them, not the order parallel workers finished in."""
    if not run:
        return episodes
    from ..settings import parse_setting_list

    try:
        settings = [label for label, _ in parse_setting_list(",".join(run.get("settings") or []))]
    except ValueError:
        settings = []
    suites = list(run.get("suites") or [])

    def rank(names: list, name) -> int:
        return names.index(name) if name in names else len(names)

    return sorted(episodes, key=lambda e: (rank(suites, e["suite"]), rank(settings, e["setting"])))


def write_report(out_dir: str | Path, baseline: str = "off") -> dict:
    """Write `summary.md`, `summary.json`, `summary.png` (and `keyframe_sweep.png`) next to the episodes.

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
    }
    (out_dir / "summary.md").write_text(format_markdown(summary), encoding="utf-8")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    if summary["settings"]:
        _plot_summary(summary, out_dir / "summary.png")
        paths["figure"] = str(out_dir / "summary.png")
        if summary["keyframe_sweep"]:
            _plot_sweep(summary, out_dir / "keyframe_sweep.png")
            paths["keyframe_figure"] = str(out_dir / "keyframe_sweep.png")
    return {**summary, "paths": paths}
