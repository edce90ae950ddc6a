"""Paired statistics for success rates: Wilson intervals, Newcombe's paired interval, the exact sign test.

- The confidence interval of a paired difference is Newcombe's hybrid score interval for paired
  proportions (Newcombe 1998, Stat Med 17:2635, method 10: Wilson intervals of the two margins combined
  with the phi correlation of the 2x2 table). Unlike the Wald interval it stays inside [-1, 1] and does not
  collapse to a point when all pairs agree.
- The p-value is the exact two-sided sign test on the discordant pairs (McNemar's exact test):
  2 * P(X <= min(b, c)), X ~ Binomial(b + c, 1/2), capped at 1, computed with integers.
"""

from __future__ import annotations

import math
from statistics import NormalDist

CI_METHOD = "Newcombe hybrid score interval for paired proportions (Newcombe 1998, method 10)"
TEST_METHOD = "exact two-sided sign test on discordant pairs (McNemar exact, binomial p = 1/2)"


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
