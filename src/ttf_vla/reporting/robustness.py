"""The report's robustness section: every setting under every arm, paired with the baseline under the same arm.

An arm is a (suite, perturbation) pair: a base suite unperturbed ("clean"), a base suite under a
`--perturb` label, or a LIBERO-PRO variant suite (`libero_object_swap`, itself perturbed or not). Pairs are
episodes of the same suite, task and initial state under the same arm, so a setting is always compared
with the baseline on the same perturbed frames and the same perturbed scenes.
"""

from __future__ import annotations

from typing import Sequence

from ..envs.perturb import KINDS, parse_perturbation
from ..envs.suites import base_suite, is_variant
from .cells import Episode, cell_stats, paired_stats, success_counts


def has_arms(episodes: Sequence[Episode]) -> bool:
    """Whether a run has anything beyond clean base suites (a robustness section is then written)."""
    return any(e.get("perturb") or is_variant(str(e["suite"])) for e in episodes)


def _arm(episode: Episode) -> tuple[str, str]:
    return str(episode["suite"]), str(episode.get("perturb") or "")


def _describe(suite: str, perturb: str, several_bases: bool, short) -> dict:
    variant = is_variant(suite)
    base = base_suite(suite) or suite
    if perturb:
        perturbation = parse_perturbation(perturb)
        kind, strength = perturbation.kind, perturbation.strength
    else:
        kind, strength = "clean", None
    parts = [suite if variant else (short(suite) if several_bases else "")]
    parts.append(perturb or ("" if variant else "clean"))
    return {
        "key": f"{suite}|{perturb}",
        "suite": suite,
        "base_suite": base,
        "perturb": perturb,
        "kind": "LIBERO-PRO" if variant and not perturb else kind,
        "strength": strength,
        "label": " ".join(p for p in parts if p),
    }


def summarize_robustness(episodes: Sequence[Episode], settings: list[str], baseline: str, confidence: float, short) -> dict:
    """Arms (in first-seen order, clean first per suite), cells and paired comparisons, and strength curves.

    `short` names a suite for a column (markdown.suite_name); `settings` gives the row order.
    """
    by_arm: dict[tuple[str, str], list[Episode]] = {}
    for episode in episodes:
        by_arm.setdefault(_arm(episode), []).append(episode)
    seen = list(by_arm)
    suites = list(dict.fromkeys(suite for suite, _ in seen))
    # Base suites before LIBERO-PRO variants (whichever invocation ran first), and per suite: clean first.
    keys = sorted(seen, key=lambda k: (is_variant(k[0]), suites.index(k[0]), bool(k[1]), seen.index(k)))
    several_bases = len({s for s, p in keys if not is_variant(s)}) > 1
    arms = [_describe(suite, perturb, several_bases, short) for suite, perturb in keys]

    cells: dict[str, dict[str, dict]] = {}
    for setting in settings:
        row = {}
        for arm, key in zip(arms, keys):
            group = [e for e in by_arm[key] if e["setting"] == setting]
            if not group:
                continue
            cell = cell_stats(group, confidence)
            entry = {name: cell[name] for name in ("n", "scored", "successes", "errors", "success_rate", "success_ci", "fusion_rate")}
            entry["per_task"] = success_counts(group, key=lambda e: str(e["task"]))
            if setting != baseline:
                base = [e for e in by_arm[key] if e["setting"] == baseline]
                entry["paired"] = paired_stats(group, base, confidence) if base else None
            row[arm["key"]] = entry
        cells[setting] = row
    return {"arms": arms, "cells": cells, "curves": _curves(arms, cells, settings)}


def _curves(arms: list[dict], cells: dict, settings: list[str]) -> list[dict]:
    """Per base suite and perturbation kind: (strength, success, fusion) per setting, the clean arm at the
    kind's neutral strength, for a plot of success and fusion rate against strength."""
    curves = []
    for suite in dict.fromkeys(a["suite"] for a in arms if a["perturb"]):
        clean = next((a for a in arms if a["suite"] == suite and not a["perturb"]), None)
        for kind in dict.fromkeys(a["kind"] for a in arms if a["suite"] == suite and a["perturb"]):
            points = [(a["strength"], a["key"]) for a in arms if a["suite"] == suite and a["kind"] == kind]
            if clean is not None:
                points.append((KINDS[kind].neutral, clean["key"]))
            points.sort()  # the neutral strength may lie between others (light: scale 1 between 0.5 and 1.4)
            series = {}
            for setting in settings:
                series[setting] = [
                    [strength, cells[setting][key]["success_rate"], cells[setting][key]["fusion_rate"]]
                    for strength, key in points
                    if key in cells[setting]
                ]
            curves.append({"suite": suite, "kind": kind, "axis": KINDS[kind].strength, "series": series})
    return curves
