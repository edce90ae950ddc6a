"""LIBERO's suites by name alone (no simulator import): step budgets and which base suite a variant is of."""

from __future__ import annotations

MAX_STEPS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
"""Policy-step budget per base suite (after the wait steps), as in OpenVLA's LIBERO evaluation."""


def base_suite(suite: str) -> str | None:
    """The base suite `suite` is, or is a variant of (LIBERO-PRO's `libero_object_swap` -> `libero_object`)."""
    name = suite.lower()
    bases = [base for base in MAX_STEPS if name == base or name.startswith(base + "_")]
    return max(bases, key=len, default=None)


def is_variant(suite: str) -> bool:
    """Whether `suite` is a perturbed variant of a base suite (a robustness arm), not a base suite itself."""
    base = base_suite(suite)
    return base is not None and base != suite.lower()
