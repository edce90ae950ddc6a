"""Action tokens <-> continuous actions, and the per-dataset normalisation statistics."""

from __future__ import annotations

import numpy as np

ACTION_DIM = 7


class ActionTokenizer:
    """OpenVLA's discretisation: 256 uniform bins over [-1, 1] mapped onto the last ids before `<PAD>`.

    token id t -> d = vocab_base - t, bin index clip(d - 1, 0, n_bins - 2), value = bin_centers[index].
    """

    def __init__(self, n_bins: int = 256, vocab_base: int = 32000):
        self.n_bins = n_bins
        self.vocab_base = vocab_base
        bins = np.linspace(-1.0, 1.0, n_bins)
        self.bin_centers = (bins[:-1] + bins[1:]) / 2.0

    def decode(self, token_ids) -> np.ndarray:
        ids = np.asarray(token_ids, dtype=np.int64)
        index = np.clip(self.vocab_base - ids - 1, 0, self.bin_centers.shape[0] - 1)
        return self.bin_centers[index]

    def encode(self, normalized) -> np.ndarray:
        """Continuous values in [-1, 1] -> the token ids whose decoding is nearest (used by tests and training)."""
        values = np.clip(np.asarray(normalized, dtype=np.float64), -1.0, 1.0)
        index = np.abs(values[..., None] - self.bin_centers).argmin(-1)
        return self.vocab_base - 1 - index


def resolve_unnorm_key(norm_stats: dict, unnorm_key: str | None) -> str:
    """The statistics key to use; None is allowed only when there is exactly one."""
    keys = sorted(norm_stats)
    if not keys:
        raise ValueError("this checkpoint has no action normalisation statistics (dataset_statistics.json / norm_stats)")
    if unnorm_key is None:
        if len(keys) == 1:
            return keys[0]
        raise ValueError(f"this checkpoint has statistics for several datasets; pass unnorm_key, one of: {', '.join(keys)}")
    if unnorm_key not in norm_stats:
        raise ValueError(f"unknown unnorm_key {unnorm_key!r}; this checkpoint has: {', '.join(keys)}")
    return unnorm_key


def unnormalize(normalized: np.ndarray, stats: dict) -> np.ndarray:
    """[-1, 1] -> dataset units via the 1st/99th percentiles; dimensions with mask False (the gripper) pass through."""
    action_stats = stats["action"]
    low = np.asarray(action_stats["q01"], dtype=np.float64)
    high = np.asarray(action_stats["q99"], dtype=np.float64)
    mask = np.asarray(action_stats.get("mask", np.ones_like(low, dtype=bool)), dtype=bool)
    return np.where(mask, 0.5 * (normalized + 1.0) * (high - low) + low, normalized)
