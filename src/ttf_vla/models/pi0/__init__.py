"""pi0 (PaliGemma + an action expert, flow matching) in plain PyTorch, loading LeRobot's checkpoint layout."""

from .checkpoint import (Pi0Checkpoint, inspect_pi0_checkpoint, is_pi0_checkpoint, load_pi0_checkpoint,
                         save_pi0_checkpoint)
from .config import GemmaSize, Pi0Config, VisionSize
from .kv_reuse import Pi0KVReuse, reuse_step
from .model import Pi0, Pi0StepOutput
from .tiny import build_pi0_model, make_pi0_checkpoint, pi0_config, random_pi0_checkpoint, tiny_pi0_tokenizer
from .tokenizer import Pi0Tokenizer

__all__ = [
    "GemmaSize",
    "Pi0",
    "Pi0Checkpoint",
    "Pi0Config",
    "Pi0KVReuse",
    "Pi0StepOutput",
    "Pi0Tokenizer",
    "VisionSize",
    "build_pi0_model",
    "inspect_pi0_checkpoint",
    "is_pi0_checkpoint",
    "load_pi0_checkpoint",
    "make_pi0_checkpoint",
    "pi0_config",
    "random_pi0_checkpoint",
    "reuse_step",
    "save_pi0_checkpoint",
    "tiny_pi0_tokenizer",
]
