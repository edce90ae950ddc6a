"""OpenVLA-OFT (parallel decoding of 8-step action chunks, L1 regression head, wrist camera, proprio) in plain
PyTorch, on OpenVLA's towers, projector and Llama, loading the reference's checkpoint layout."""

from .actions import normalize_proprio, unnormalize_chunk
from .adapter import OFTStepOutput
from .checkpoint import (OFTCheckpoint, inspect_oft_checkpoint, is_oft_checkpoint, load_oft_checkpoint,
                         save_oft_checkpoint)
from .config import OFTConfig
from .kv_reuse import KVReuse
from .heads import L1RegressionActionHead, MLPResNet, ProprioProjector
from .layout import camera_names
from .model import OpenVLAOFT
from .tiny import build_oft_model, make_oft_checkpoint, oft_config, random_oft_checkpoint

__all__ = [
    "L1RegressionActionHead",
    "MLPResNet",
    "OFTCheckpoint",
    "KVReuse",
    "OFTConfig",
    "OFTStepOutput",
    "OpenVLAOFT",
    "ProprioProjector",
    "build_oft_model",
    "camera_names",
    "inspect_oft_checkpoint",
    "is_oft_checkpoint",
    "load_oft_checkpoint",
    "make_oft_checkpoint",
    "normalize_proprio",
    "oft_config",
    "random_oft_checkpoint",
    "save_oft_checkpoint",
    "unnormalize_chunk",
]
