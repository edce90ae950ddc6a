"""OpenVLA (DINOv2 + SigLIP + Llama-2) in plain PyTorch, loading the real checkpoint layout."""

from .actions import ActionTokenizer, resolve_unnorm_key, unnormalize
from .checkpoint import Checkpoint, CheckpointError, inspect_checkpoint, load_checkpoint, save_checkpoint
from .config import OpenVLAConfig
from .model import OpenVLA
from .records import StepOutput
from .processor import ImageProcessor
from .tiny import build_model, make_checkpoint, small_config
from .tokenizer import PromptTokenizer

__all__ = [
    "ActionTokenizer",
    "Checkpoint",
    "CheckpointError",
    "ImageProcessor",
    "OpenVLA",
    "OpenVLAConfig",
    "PromptTokenizer",
    "StepOutput",
    "build_model",
    "inspect_checkpoint",
    "load_checkpoint",
    "make_checkpoint",
    "resolve_unnorm_key",
    "save_checkpoint",
    "small_config",
    "unnormalize",
]
