"""The statistics of a group of episodes: one cell's counts, rates and times, and a paired comparison.

An episode whose `error` is set is neither a success nor a failure: it is left out of every rate, time and
pair. Pairs are episodes of the same (suite, task, init_state), both without error.
"""

from __future__ import annotations

from typing import Any, Sequence

from ..measure.latency import tail_latency
from .stats import newcombe_paired_interval, sign_test_p, wilson_interval

Episode = dict[str, Any]


def is_error(episode: Episode) -> bool:
    return episode.get("error") not in (None, "")


def cell_stats(episodes: Sequence[Episode], confidence: float) -> dict:
    """Counts, rates and per-step times of one (suite, setting) cell."""
    scored = [e for e in episodes if not is_error(e)]
    successes = sum(1 for e in scored if bool(e["success"]))
    reused = sum(int(e.get("reused_slots") or 0) for e in scored)
    total = sum(int(e.get("total_slots") or 0) for e in scored)
    steps = sum(int(e.get("steps") or 0) for e in scored)
    # Policy queries: one per step, except OpenVLA-OFT's, each a chunk of actions (its lines count them).
    queries = sum(int(e["queries"]) if "queries" in e else int(e.get("steps") or 0) for e in scored)
    policy_ms = sum(float(e.get("policy_ms") or 0.0) for e in scored)
    counted = all("policy_flops" in e for e in scored)  # lines written before FLOPs were recorded have none
    policy_flops = sum(int(e["policy_flops"]) for e in scored) if counted else None
    env_ms = sum(float(e.get("env_ms") or 0.0) for e in scored)
    interval = wilson_interval(successes, len(scored), confidence)
    # Tail latency over every policy step of the cell, when every episode recorded its steps (older lines did not).
    recorded = all(isinstance(e.get("policy_step_ms"), list) for e in scored)
    tail = tail_latency(ms for e in scored for ms in e["policy_step_ms"]) if scored and recorded else None
    per_camera = None  # OpenVLA-OFT with TTF: each camera's own fusion rate
    if scored and all("total_slots_per_camera" in e for e in scored):
        cameras = list(scored[0]["total_slots_per_camera"])
        per_camera = {c: sum(e["reused_slots_per_camera"][c] for e in scored) / max(1, sum(e["total_slots_per_camera"][c] for e in scored))
                      for c in cameras}
    return {
        "n": len(episodes),
        "scored": len(scored),
        "successes": successes,
        "failures": len(scored) - successes,
        "errors": len(episodes) - len(scored),
        "success_rate": successes / len(scored) if scored else None,
        "success_ci": list(interval) if interval else None,
        "fusion_rate": reused / total if total else None,
        "fusion_rate_per_camera": per_camera,
        "reused_slots": reused,
        "total_slots": total,
        "mean_steps": steps / len(scored) if scored else None,
        "steps": steps,
        "queries": queries,
        "mean_queries": queries / len(scored) if scored else None,
        "policy_ms_per_step": policy_ms / steps if steps else None,
        "policy_ms_per_query": policy_ms / queries if queries else None,
        "policy_gflops_per_step": policy_flops / steps / 1e9 if steps and policy_flops is not None else None,
        "env_ms_per_step": env_ms / steps if steps else None,
        "policy_step_tail_ms": tail,
        "mean_episode_s": sum(float(e.get("episode_s") or 0.0) for e in scored) / len(scored) if scored else None,
    }


def success_counts(episodes: Sequence[Episode], key) -> dict[str, list[int]]:
    """key(episode) -> [successes, scored episodes], in first-seen order; a group of errors alone is left out."""
    counts: dict[str, list[int]] = {}
    for episode in episodes:
        if not is_error(episode):
            count = counts.setdefault(key(episode), [0, 0])
            count[0] += bool(episode["success"])
            count[1] += 1
    return counts


def paired_stats(setting: Sequence[Episode], baseline: Sequence[Episode], confidence: float) -> dict:
    """Compare a setting with the baseline on pairs (same suite, task, init_state), both without error."""
    base = {(e["suite"], e["task"], e["init_state"]): e for e in baseline if not is_error(e)}
    both = only_setting = only_baseline = neither = unpaired = 0
    for episode in setting:
        if is_error(episode):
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
