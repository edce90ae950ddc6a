"""The report's figures: success per suite and setting with fusion rates, and the keyframe sweep."""

from __future__ import annotations

import math
from pathlib import Path

from .markdown import suite_name

MATPLOTLIB_HINT = "pip install 'ttf-vla[libero]'"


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


def plot_summary(summary: dict, path: Path) -> None:
    """Grouped bars of success per suite and setting (with Wilson 95% error bars), fusion rate beside."""
    Figure = _figure_class()
    settings, suites = summary["settings"], summary["suites"]
    groups = [*suites, "Avg"] if len(suites) > 1 else list(suites)
    names = [suite_name(s) for s in suites] + (["Avg"] if len(suites) > 1 else [])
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
        fusion_axes.set_xticks(range(len(suites)), [suite_name(s) for s in suites])
        fusion_axes.set_ylabel("fusion rate %")
        fusion_axes.set_ylim(0, 100)
        fusion_axes.set_title("Reused token slots")
    figure.savefig(path, dpi=120)


def plot_sweep(summary: dict, path: Path) -> None:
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
        success_axes.plot(ks, success, "o-", color=f"C{index}", label=f"{suite_name(suite)} success")
        fusion_axes.plot(ks, fusion, "s--", color=f"C{index}", alpha=0.6, label=f"{suite_name(suite)} fusion")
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


_AXIS_NAMES = {"q": "JPEG quality q (lower is stronger)", "distance": "camera offset (m)", "scale": "light scale"}


def plot_robustness(summary: dict, path: Path) -> None:
    """Per perturbation kind (a column each): success (top) and fusion rate (bottom) against its strength,
    a line per setting; the unperturbed arm sits at the kind's neutral strength."""
    Figure = _figure_class()
    curves = summary["robustness"]["curves"]
    settings = summary["settings"]
    fused = [s for s in settings if summary["configs"].get(s) is not None]
    several = len({curve["suite"] for curve in curves}) > 1
    figure = Figure(figsize=(max(4.0, 3.2 * len(curves)), 5.6), layout="constrained")
    axes = figure.subplots(2, len(curves), squeeze=False, sharey="row")
    for column, curve in enumerate(curves):
        success_axes, fusion_axes = axes[0][column], axes[1][column]
        for setting in settings:
            points = curve["series"].get(setting) or []
            color = f"C{settings.index(setting)}"
            x = [p[0] for p in points]
            success_axes.plot(x, [100 * p[1] if p[1] is not None else math.nan for p in points], "o-", color=color,
                              label=setting if column == 0 else None)
            if setting in fused:
                fusion_axes.plot(x, [100 * p[2] if p[2] is not None else math.nan for p in points], "s--", color=color)
        title = curve["kind"] + (f" ({suite_name(curve['suite'])})" if several else "")
        success_axes.set_title(title)
        fusion_axes.set_xlabel(_AXIS_NAMES.get(curve["axis"], curve["axis"]))
        success_axes.set_ylim(0, 105)
        fusion_axes.set_ylim(0, 100)
    axes[0][0].set_ylabel("success %")
    axes[1][0].set_ylabel("fusion rate %")
    figure.legend(loc="outside lower center", ncols=min(len(settings), 5), fontsize="small")
    figure.suptitle("Success and fusion rate under perturbations" + _drift_title(summary))
    figure.savefig(path, dpi=120)
