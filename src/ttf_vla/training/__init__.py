"""Behaviour cloning of small OpenVLA models on scripted demonstrations (`ttf-vla train`)."""

from .data import DemoData, action_statistics, load_demos, normalize
from .trainer import TrainConfig, Trainer, train

__all__ = ["DemoData", "TrainConfig", "Trainer", "action_statistics", "load_demos", "normalize", "train"]
