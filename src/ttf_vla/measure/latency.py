"""Tail latency of a list of step times: the figures a fixed-rate control loop is sized by."""

from __future__ import annotations

import math
from typing import Iterable

QUANTILES = (50, 90, 99)


def tail_latency(values_ms: Iterable[float]) -> dict[str, float] | None:
    """{"p50", "p90", "p99", "max"} in ms by the nearest-rank method (the smallest value with at least p%
    of the values at or below it), so every figure is a step that happened; None for no values."""
    ordered = sorted(float(v) for v in values_ms)
    if not ordered:
        return None
    figures = {f"p{q}": round(ordered[max(0, math.ceil(q / 100 * len(ordered)) - 1)], 3) for q in QUANTILES}
    figures["max"] = round(ordered[-1], 3)
    return figures


def format_tail(figures: dict[str, float] | None) -> str:
    if figures is None:
        return "no steps"
    return " / ".join(f"{figures[key]:.1f}" for key in ("p50", "p90", "p99", "max")) + " ms (p50 / p90 / p99 / max)"
