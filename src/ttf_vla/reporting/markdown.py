"""The report as markdown: the paper's Table 1 / Table 4 shape, paired comparisons, timing, the K sweep."""

from __future__ import annotations

from typing import Iterable, Sequence

from .stats import CI_METHOD, TEST_METHOD

# The paper's column names for the four LIBERO suites; any other suite keeps its own name.
_SUITE_NAMES = {"libero_object": "Object", "libero_spatial": "Spatial", "libero_goal": "Goal", "libero_10": "Long"}
_ERRORS_LISTED = 5


def suite_name(suite: str) -> str:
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


def _per_camera_lines(summary: dict, table) -> list[str]:
    """OpenVLA-OFT with TTF: each camera's fusion rate per setting and suite (the wrist view moves with the hand)."""
    rows = []
    for setting, per_suite in summary["cells"].items():
        for suite, cell in per_suite.items():
            for camera, rate in (cell.get("fusion_rate_per_camera") or {}).items():
                rows.append([f"`{setting}`", suite_name(suite), camera, _pct(rate)])
    if not rows:
        return []
    return ["## Fusion per camera", "", *table(["setting", "suite", "camera", "fusion %"], rows), ""]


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
        f"suites: {', '.join(summary['suites_run'])}.",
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

    if not suites:  # every episode is perturbed or of a LIBERO-PRO variant
        return "\n".join([*lines, *_robustness_lines(summary, table), *_timing_lines(summary, table)])
    multi = len(suites) > 1
    baseline = summary["baseline"]
    compare = summary["baseline_present"] and bool(summary["comparisons"])
    header = ["setting", *(f"{suite_name(s)} %" for s in suites)]
    header += ["Avg %"] if multi else []
    header += [f"fusion {suite_name(s)} %" if multi else "fusion %" for s in suites]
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
    lines += _per_camera_lines(summary, table)

    if compare and multi:
        per_rows = []
        for setting, comparison in summary["comparisons"].items():
            for suite, c in comparison["suites"].items():
                if not c["pairs"]:
                    per_rows.append([f"`{setting}`", suite_name(suite), "0", "-", "-", "-", "-", "-"])
                    continue
                low, high = c["ci"]
                per_rows.append([
                    f"`{setting}`",
                    suite_name(suite),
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

    tasks = summary.get("tasks", [])
    if len(tasks) > 1:
        def task_name(key: str) -> str:
            suite, task = key.rsplit("/", 1)
            return f"{suite_name(suite)} {task}" if len(suites) > 1 else f"task {task}"

        def count(setting: str, key: str) -> str:
            entry = summary["per_task"][setting].get(key)
            return "-" if entry is None else f"{entry[0]}/{entry[1]}"

        lines += ["## Per task (successes / scored episodes)", ""]
        lines += table(["setting", *map(task_name, tasks)], [[f"`{s}`", *(count(s, k) for k in tasks)] for s in settings])
        lines.append("")

    lines += _robustness_lines(summary, table)
    lines += _timing_lines(summary, table)

    sweep = summary.get("keyframe_sweep")
    if sweep:
        labels = {k: names for k, names in sweep["settings"]}
        sweep_suites = list(sweep["suites"])
        by_suite = {suite: {row[0]: row for row in rows} for suite, rows in sweep["suites"].items()}
        header = ["K", "settings"]
        header += [f"{suite_name(s)} % (n)" if len(sweep_suites) > 1 else "success % (n)" for s in sweep_suites]
        header += [f"fusion {suite_name(s)} %" if len(sweep_suites) > 1 else "fusion %" for s in sweep_suites]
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


def _timing_lines(summary: dict, table) -> list[str]:
    """Policy and simulator time per setting, its tail latencies, and its ratio to the baseline."""
    lines = ["## Timing", ""]
    baseline, settings = summary["baseline"], summary["settings"]
    base_policy = summary["timing"].get(baseline, {}).get("policy_ms_per_step") if summary["baseline_present"] else None
    # OpenVLA-OFT answers a chunk per query: its queries and their cost get columns of their own.
    chunked = any(t.get("mean_queries") not in (None, t.get("mean_steps")) for t in summary["timing"].values())
    timing_header = ["setting", "policy ms/step", "policy p50 / p90 / p99 / max ms", "env ms/step", "mean steps", "episode s"]
    if chunked:
        timing_header[2] = "policy p50 / p90 / p99 / max ms per query"
        timing_header[5:5] = ["mean queries", "policy ms/query"]
    if base_policy:
        timing_header.append(f"policy / `{baseline}`")
    # Counted, so load cannot move them (lines written before they were recorded have none).
    gflops = {s: summary["timing"][s].get("policy_gflops_per_step") for s in settings}
    base_gflops = gflops.get(baseline) if summary["baseline_present"] else None
    counted = any(value is not None for value in gflops.values())
    if counted:
        timing_header.append("GFLOPs/step")
        if base_gflops:
            timing_header.append(f"GFLOPs / `{baseline}`")
    timing_rows = []
    for setting in settings:
        t = summary["timing"][setting]
        tail = t.get("policy_step_tail_ms")
        tail_text = "-" if not tail else " / ".join(_ms(tail[k]) for k in ("p50", "p90", "p99", "max"))
        row = [f"`{setting}`", _ms(t["policy_ms_per_step"]), tail_text, _ms(t["env_ms_per_step"]), _ms(t["mean_steps"])]
        if chunked:
            row += [_ms(t.get("mean_queries")), _ms(t.get("policy_ms_per_query"))]
        row.append("-" if t["mean_episode_s"] is None else f"{t['mean_episode_s']:.2f}")
        if base_policy:
            policy = t["policy_ms_per_step"]
            row.append("-" if policy is None else f"{policy / base_policy:.3f}")
        if counted:
            row.append("-" if gflops[setting] is None else f"{gflops[setting]:.3f}")
            if base_gflops:
                row.append("-" if gflops[setting] is None else f"{gflops[setting] / base_gflops:.3f}")
        timing_rows.append(row)
    lines += table(timing_header, timing_rows)
    lines += ["", "Per step = summed over the scored episodes, divided by their policy steps. p50 / p90 / p99 / max: "
              "over every policy step of the scored episodes, nearest rank (episodes that did not record their "
              "steps give -)."]
    if counted:
        lines.append("GFLOPs/step: the matmuls every query executed, counted, over the same steps; unlike the times, "
                     "load does not move it.")
    if chunked:
        lines.append("A query of a chunking policy (OpenVLA-OFT, pi0) answers a chunk of actions, whose first ones the "
                     "protocol executes open loop before the next query: its steps are actions, and its tail latencies "
                     "are per query.")
    workers = (summary.get("run") or {}).get("workers") or 1
    if workers > 1:
        lines.append(f"The episodes ran on {workers} workers at once, sharing the machine: these times include "
                     "that contention, and settings compare only as far as their episodes met the same load. "
                     "For timings that compare, run with `--workers 1` or use `benchmarks/step_time.py`.")
    if summary.get("timing_scope") == "arms":
        lines.append("No episode ran unperturbed on a base suite: these times pool every arm's episodes.")
    lines.append("")
    return lines


def _robustness_lines(summary: dict, table) -> list[str]:
    """Settings (rows) under each arm (columns): success with the paired difference to the baseline under
    the same arm, then the fusion rate per arm."""
    robustness = summary.get("robustness")
    if not robustness:
        return []
    arms, cells, baseline = robustness["arms"], robustness["cells"], summary["baseline"]
    settings = summary["settings"]

    def success(setting: str, arm: dict) -> str:
        cell = cells[setting].get(arm["key"])
        if cell is None:
            return "-"
        text = f"{_pct(cell['success_rate'])} (n={cell['scored']}" + (f", {cell['errors']} err)" if cell["errors"] else ")")
        paired = cell.get("paired")
        if paired and paired["pairs"]:
            low, high = paired["ci"]
            text += f" {_pp(paired['difference'])} [{_pp(low)}, {_pp(high)}]"
        return text

    def fusion(setting: str, arm: dict) -> str:
        cell = cells[setting].get(arm["key"])
        return "-" if cell is None else _pct(cell["fusion_rate"])

    header = ["setting", *(f"{arm['label']} %" for arm in arms)]
    lines = ["## Robustness", ""]
    lines += table(header, [[f"`{s}`", *(success(s, arm) for arm in arms)] for s in settings])
    lines += [
        "",
        f"Each cell: success % (scored episodes) and, for a setting other than `{baseline}`, its paired difference with "
        f"`{baseline}` under the same arm in pp [95% CI] (same suite, task and initial state, the same perturbed frames "
        f"and scenes; CI: {CI_METHOD}). LIBERO-PRO variant suites are arms of their own.",
        "",
    ]
    fused = [s for s in settings if summary["configs"].get(s) is not None]
    if fused:
        lines += ["### Fusion rate under each arm", ""]
        lines += table(["setting", *(f"{arm['label']} %" for arm in arms)], [[f"`{s}`", *(fusion(s, arm) for arm in arms)] for s in fused])
        lines.append("")

    def pairs(setting: str, arm: dict) -> str:
        paired = (cells[setting].get(arm["key"]) or {}).get("paired")
        if not paired or not paired["pairs"]:
            return "-"
        return f"+{paired['setting_only']}/-{paired['baseline_only']}, p {_p(paired['p_value'])}"

    compared = [s for s in settings if s != baseline and any(cells[s].get(arm["key"], {}).get("paired") for arm in arms)]
    if compared:
        lines += ["### Pairs won and lost under each arm", ""]
        lines += table(["setting", *(arm["label"] for arm in arms)], [[f"`{s}`", *(pairs(s, arm) for arm in arms)] for s in compared])
        lines += ["", f"+/-: pairs where only the setting / only `{baseline}` succeeded; p: {TEST_METHOD}.", ""]

    tasks = sorted({task for row in cells.values() for cell in row.values() for task in cell["per_task"]}, key=int)
    rows = []
    for arm in arms:
        for setting in settings:
            cell = cells[setting].get(arm["key"])
            if cell is not None:
                counts = [cell["per_task"].get(task) for task in tasks]
                rows.append([arm["label"], f"`{setting}`", *("-" if c is None else f"{c[0]}/{c[1]}" for c in counts)])
    lines += ["### Per task under each arm (successes / scored episodes)", ""]
    lines += table(["arm", "setting", *(f"task {task}" for task in tasks)], rows)
    lines.append("")
    return lines
