"""OFT's normalisation (BOUNDS_Q99): proprio into [-1, 1] before the projector, the chunk back to dataset units.

Both follow the reference (`prismatic/vla/datasets/rlds/utils/data_utils.py`, `modeling_prismatic.py`),
including its 1e-8 in the denominator, which OpenVLA's own un-normalisation lacks.
"""

from __future__ import annotations

import numpy as np

EPS = 1e-8


def _bounds(stats: dict, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if what not in stats:
        raise ValueError(f"these statistics have no {what!r} entry (keys: {', '.join(sorted(stats))}); "
                         f"an OFT checkpoint's dataset_statistics.json has 'action' and 'proprio'")
    s = stats[what]
    low = np.asarray(s["q01"], dtype=np.float64)
    high = np.asarray(s["q99"], dtype=np.float64)
    mask = np.asarray(s.get("mask", np.ones_like(low, dtype=bool)), dtype=bool)
    return low, high, mask


def normalize_proprio(proprio, stats: dict) -> np.ndarray:
    """Raw proprio [..., P] (eef position, axis-angle, gripper qpos) -> [-1, 1], clipped."""
    low, high, mask = _bounds(stats, "proprio")
    proprio = np.asarray(proprio, dtype=np.float64)
    if proprio.shape[-1] != low.shape[0]:
        raise ValueError(f"proprio has {proprio.shape[-1]} values, its statistics {low.shape[0]}")
    return np.clip(np.where(mask, 2.0 * (proprio - low) / (high - low + EPS) - 1.0, proprio), -1.0, 1.0)


def unnormalize_chunk(normalized, stats: dict) -> np.ndarray:
    """The head's output [..., A] -> dataset units; the gripper (mask False) passes through, in [0, 1]."""
    low, high, mask = _bounds(stats, "action")
    normalized = np.asarray(normalized, dtype=np.float64)
    if normalized.shape[-1] != low.shape[0]:
        raise ValueError(f"actions have {normalized.shape[-1]} values, their statistics {low.shape[0]}")
    return np.where(mask, 0.5 * (normalized + 1.0) * (high - low + EPS) + low, normalized)
