"""Behaviour cloning of a small OpenVLA-OFT: L1 on 8-step action chunks, from both cameras and the proprio.

As OFT's fine-tuning: the target of the sample at step t is the chunk of actions t .. t + 7, normalised with
the dataset's q01/q99 (the gripper raw, in [0, 1]), the steps past an episode's end repeating its last action;
the proprio is normalised with its own q01/q99. The forward is the inference one (`OpenVLAOFT`), with grad.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, TextIO

import numpy as np
import torch

from ..envs.preprocess import policy_action
from ..models.openvla.checkpoint import load_checkpoint
from ..models.oft import (OFTConfig, OpenVLAOFT, build_oft_model, is_oft_checkpoint, load_oft_checkpoint,
                          normalize_proprio, save_oft_checkpoint)
from .data import action_statistics, column, normalize, read_labels, row_indices
from .frames import stack_frames
from .trainer import FRAMES_DIR, SHARD_BYTES, Trainer


@dataclass
class OFTDemoData:
    frames: torch.Tensor  # [M, H, W, 3] uint8, the third-person camera
    wrist_frames: torch.Tensor  # [M, H, W, 3] uint8
    proprio: torch.Tensor  # [M, 8] float32, normalised
    chunks: torch.Tensor  # [M, chunk, 7] float32, the targets, normalised (gripper in [0, 1])
    prompt_index: torch.Tensor  # [M] index into instructions
    episode_index: torch.Tensor  # [M]
    task_index: torch.Tensor  # [M]
    instructions: list[str]
    norm_stats: dict  # {unnorm_key: {"action": ..., "proprio": ...}}
    episodes: int
    digest: str

    def __len__(self) -> int:
        return self.frames.shape[0]


def proprio_statistics(proprio: np.ndarray) -> dict:
    p = np.asarray(proprio, dtype=np.float64)
    return {"mean": p.mean(0).tolist(), "std": p.std(0).tolist(), "max": p.max(0).tolist(), "min": p.min(0).tolist(),
            "q01": np.quantile(p, 0.01, axis=0).tolist(), "q99": np.quantile(p, 0.99, axis=0).tolist()}


def chunk_targets(actions: np.ndarray, chunk: int) -> np.ndarray:
    """[T, A] -> [T, chunk, A]: row t holds actions t .. t + chunk - 1, the last action repeated past the end."""
    steps = actions.shape[0]
    index = np.minimum(np.arange(steps)[:, None] + np.arange(chunk)[None, :], steps - 1)
    return actions[index]


def load_oft_demos(roots: str | Path | list, unnorm_key: str, chunk: int, tasks: Iterable[int] | None = None,
                   task_folders: dict[int, set[str]] | None = None, cache: str | Path | None = None,
                   stream: TextIO | None = None) -> OFTDemoData:
    """Every kept episode (as `data.load_demos`) with its wrist frames and proprio, which format-2 folders hold;
    the frames memory-mapped under `cache` if given (`frames.stack_frames`)."""
    paths, episodes, instructions, digest = read_labels(roots, tasks, task_folders)
    lacking = [str(path) for path, e in zip(paths, episodes) if e.proprio is None]
    if lacking:
        raise ValueError(f"OpenVLA-OFT trains on the wrist camera and the proprio, which {len(lacking)} episodes lack "
                         f"(e.g. {lacking[0]}): collect them again with this version of `ttf-vla demos collect` (format 2)")
    actions = [policy_action(e.actions) for e in episodes]
    stats = action_statistics(np.concatenate(actions), len(paths))
    stats["proprio"] = proprio_statistics(np.concatenate([e.proprio for e in episodes]))
    chunks = [chunk_targets(normalize(a, stats), chunk) for a in actions]
    stacked = stack_frames(paths, [len(a) for a in actions], ("frames", "wrist_frames"), digest, cache, stream)
    return OFTDemoData(
        frames=stacked["frames"],
        wrist_frames=stacked["wrist_frames"],
        proprio=column([normalize_proprio(e.proprio, stats).astype(np.float32) for e in episodes]),
        chunks=column([c.astype(np.float32) for c in chunks]),
        instructions=instructions,
        norm_stats={unnorm_key: stats},
        episodes=len(paths),
        digest=digest,
        **row_indices(episodes, instructions),
    )


def predicted_chunks(model: OpenVLAOFT, pixel_values: torch.Tensor, prompts: list[list[int]], proprio: torch.Tensor) -> torch.Tensor:
    """The normalised chunks [B, chunk, 7] of a batch (the inference path, with grad). Every row sees every
    row, so padding would be read: the decoder runs in groups of one prompt length, the towers on the whole
    batch (ten tasks' prompts have seven lengths; one tower pass made a step about 12% faster)."""
    out = proprio.new_empty(len(prompts), model.config.chunk, model.config.action_dim)
    lengths = torch.tensor([len(p) for p in prompts])
    patches = model.vision_embeddings(model.image_features(pixel_values))
    for length in lengths.unique().tolist():
        rows = torch.nonzero(lengths == length).flatten()
        ids = torch.tensor([prompts[i] for i in rows.tolist()], device=pixel_values.device)
        out[rows] = model.decode_actions(model.embed_sequence(ids, patches[rows], proprio[rows]), length).to(out.dtype)
    return out


def chunk_l1(predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    return (predicted.float() - targets).abs().mean()


def gripper_accuracy(predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """The share of gripper commands on the right side of 0.5 (what the LIBERO protocol binarises)."""
    return ((predicted[..., -1] > 0.5) == (targets[..., -1] > 0.5)).float().mean()


class OFTTrainer(Trainer):
    """`Trainer` for OpenVLA-OFT: both cameras (each its own random crop and jitter), the proprio token, L1
    on the chunk; an OFT checkpoint out. `--init` takes an OFT checkpoint of the same size, or an OpenVLA
    one whose VLA then starts this model's (the head and the proprio projector start random)."""

    METRIC = "gripper_acc"

    def load_data(self) -> OFTDemoData:
        c = self.config
        return load_oft_demos(self.demos, c.unnorm_key, OFTConfig.chunk, c.task_list(), c.folders(), self.out / FRAMES_DIR,
                              self.stream)

    def build_model(self, model_config) -> OpenVLAOFT:
        return build_oft_model(OFTConfig(vla=model_config), seed=self.config.seed)

    def save_model(self, model: OpenVLAOFT, path: Path) -> None:
        save_oft_checkpoint(model, path, self.tokenizer, self.processor, self.data.norm_stats, step=self.step,
                            max_shard_bytes=SHARD_BYTES)  # the reference names the .pt files by their step

    def loss_on(self, index: torch.Tensor, augment: bool) -> tuple[torch.Tensor, torch.Tensor]:
        pixel_values = torch.cat([self.pixels(self.data.frames[index], augment),
                                  self.pixels(self.data.wrist_frames[index], augment)], dim=1)
        prompts = [self.prompts[i] for i in self.data.prompt_index[index].tolist()]
        targets = self.data.chunks[index]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.config.precision == "bf16"):
            predicted = predicted_chunks(self.model, pixel_values, prompts, self.data.proprio[index])
        return chunk_l1(predicted, targets), gripper_accuracy(predicted, targets)

    def _load_init(self, path: str) -> None:
        if is_oft_checkpoint(path):
            start, ours = load_oft_checkpoint(path, dtype=torch.float32).model, self.model
        else:
            start, ours = load_checkpoint(path, dtype=torch.float32).model, self.model.vla
        theirs, mine = start.state_dict(), ours.state_dict()
        if set(theirs) != set(mine) or any(theirs[k].shape != mine[k].shape for k in mine):
            raise ValueError(f"--init {path} is not a {self.config.size!r} checkpoint (OFT starts from one of its own "
                             f"size, OFT or OpenVLA; it does not widen)")
        ours.load_state_dict(theirs)
        if ours is self.model.vla:
            print(f"the VLA starts from OpenVLA {path}; the action head and the proprio projector start random",
                  file=self.stream)
