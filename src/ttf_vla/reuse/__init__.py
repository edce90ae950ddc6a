"""Reuse across steps, model-free: VLA-Cache's selection rules, TTF on VLA-Cache, and the setting configs.

The model side (the prefill loop that drops rows, the per-episode caches, ttf-kqv) lives in
`ttf_vla.models.openvla.reuse`.
"""

from .config import (
    SETTING_NAMES,
    TTF_KQV,
    VLA_CACHE,
    VLA_CACHE_TTF,
    VLACacheConfig,
    importance_ttf_config,
)
from .importance import ImportanceFusion, ImportanceMasks
from .vla_cache import (
    attention_entropy,
    drop_counts,
    mask_to_positions,
    patch_cosine_similarity,
    patchify,
    reusable_mask,
    reuse_schedule,
    static_patch_mask,
)

__all__ = [
    "SETTING_NAMES",
    "TTF_KQV",
    "VLA_CACHE",
    "VLA_CACHE_TTF",
    "VLACacheConfig",
    "importance_ttf_config",
    "ImportanceFusion",
    "ImportanceMasks",
    "attention_entropy",
    "drop_counts",
    "mask_to_positions",
    "patch_cosine_similarity",
    "patchify",
    "reusable_mask",
    "reuse_schedule",
    "static_patch_mask",
]
