"""Temporal Token Fusion core: configuration, detectors, mask sources and per-episode state. Imports only torch
and itself."""

from .cameras import CameraFusion
from .config import PRESETS, TTFConfig, preset
from .detectors import (
    combine_masks,
    fuse_tokens,
    grayscale,
    is_keyframe,
    joint_topk_masks,
    patch_pixel_difference,
    pixel_change_mask,
    relevance_scores,
    rolling_refresh_mask,
    topk_mask,
)
from .sources import DetectorMasks, MaskSource, SourceMasks, StepCues
from .state import FusionStats, FusionStep, TemporalFusion

__all__ = [
    "CameraFusion",
    "PRESETS",
    "TTFConfig",
    "preset",
    "combine_masks",
    "fuse_tokens",
    "grayscale",
    "is_keyframe",
    "joint_topk_masks",
    "patch_pixel_difference",
    "pixel_change_mask",
    "relevance_scores",
    "rolling_refresh_mask",
    "topk_mask",
    "DetectorMasks",
    "MaskSource",
    "SourceMasks",
    "StepCues",
    "FusionStats",
    "FusionStep",
    "TemporalFusion",
]
