"""Temporal Token Fusion core: configuration, detectors and per-episode state. No model imports."""

from .config import PRESETS, TTFConfig, parse_ttf, parse_ttf_list, preset
from .detectors import (
    combine_masks,
    fuse_tokens,
    grayscale,
    is_keyframe,
    patch_pixel_difference,
    pixel_change_mask,
    relevance_scores,
    topk_mask,
)
from .state import FusionStats, FusionStep, TemporalFusion

__all__ = [
    "PRESETS",
    "TTFConfig",
    "parse_ttf",
    "parse_ttf_list",
    "preset",
    "combine_masks",
    "fuse_tokens",
    "grayscale",
    "is_keyframe",
    "patch_pixel_difference",
    "pixel_change_mask",
    "relevance_scores",
    "topk_mask",
    "FusionStats",
    "FusionStep",
    "TemporalFusion",
]
