"""Behaviour cloning of small OpenVLA and OpenVLA-OFT models on scripted demonstrations (`ttf-vla train`)."""

from .data import DemoData, action_statistics, load_demos, normalize
from .oft import OFTTrainer, load_oft_demos
from .run import train
from .trainer import TrainConfig, Trainer

__all__ = ["DemoData", "OFTTrainer", "TrainConfig", "Trainer", "action_statistics", "load_demos", "load_oft_demos",
           "normalize", "train"]
