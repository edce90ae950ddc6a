"""OpenVLA-OFT as a policy: two camera images, proprio and an instruction -> a chunk of actions.

`act_chunk(image, wrist_image, proprio, instruction, unnorm_key)` answers the chunk in dataset units (the
gripper in [0, 1], 1 = open, as OpenVLA's); the caller executes it open loop (LIBERO: all 8 actions) before
the next query. `reset()` starts an episode. The model is stateless; the policy keeps the episode's count
of queries and the last query's record.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from . import flops
from .models.openvla.actions import resolve_unnorm_key
from .fusion import FusionStats
from .models.oft import OFTCheckpoint, normalize_proprio, unnormalize_chunk
from .settings import parse_setting


@dataclass
class ChunkRecord:
    """What happened at one OFT query (batch of one)."""

    step: int  # the query's index in the episode (not the action's: a query answers `len(chunk)` actions)
    chunk: np.ndarray  # [chunk, action_dim] in dataset units
    ms: float
    flops: int = 0
    flops_by_phase: dict[str, int] = field(default_factory=dict)
    phase_ms: dict[str, float] = field(default_factory=dict)
    is_keyframe: bool = False  # no TTF on OFT yet: every query computes everything
    batch: int = 1  # OFT queries run alone

    def to_json(self) -> dict:
        return {
            "step": self.step,
            "chunk": [[float(a) for a in action] for action in self.chunk],
            "ms": round(self.ms, 3),
            "flops": self.flops,
        }


def oft_setting(spec: str | None):
    """The setting `spec` means on OpenVLA-OFT (a clear error for one it cannot run), from the label alone."""
    setting = parse_setting(spec)
    if setting.kind != "off":
        raise ValueError(f"setting {setting.label or setting.kind!r} does not run on OpenVLA-OFT yet: TTF on two "
                         f"cameras (a mask per camera) is being built; OFT runs with 'off'")
    return setting


class OFTPolicy:
    """OpenVLA-OFT with its reference's inputs: the third-person image, the wrist image and the 8-d proprio
    (eef position, axis-angle, finger joints), raw; the policy normalises the proprio with the checkpoint's
    statistics of `unnorm_key`, as the reference does."""

    def __init__(self, checkpoint: OFTCheckpoint, setting: str | None = None):
        self.checkpoint = checkpoint
        self.model = checkpoint.model
        self.setting = oft_setting(setting)
        self.fusion = None  # TTF state (none yet on OFT)
        self.profile = False  # True: phase times wait for the GPU at phase boundaries (costs syncs)
        self.step = 0
        self.last: ChunkRecord | None = None

    @property
    def stats(self) -> FusionStats:
        return FusionStats()  # nothing fused (TTF on OFT: to come)

    @property
    def chunk_size(self) -> int:
        return self.model.config.chunk

    def reset(self) -> None:
        """Start a new episode: the next query is query 0."""
        self.step = 0
        self.last = None

    def act_chunk(self, image, wrist_image, proprio, instruction: str, unnorm_key: str | None = None) -> np.ndarray:
        start = time.perf_counter()
        stats = self.checkpoint.norm_stats[resolve_unnorm_key(self.checkpoint.norm_stats, unnorm_key)]
        state = np.asarray(proprio, dtype=np.float64)
        if state.shape != (self.model.config.proprio_dim,) or not np.all(np.isfinite(state)):
            raise ValueError(f"proprio must be {self.model.config.proprio_dim} finite values (eef position, axis-angle, "
                             f"finger joints), got shape {state.shape}")
        prompt = self.checkpoint.tokenizer.prompt_ids(instruction)
        processor = self.checkpoint.processor
        device = self.model.device
        pixel_values = torch.cat([processor(image).pixel_values, processor(wrist_image).pixel_values], dim=1).to(device)
        input_ids = torch.tensor([prompt], device=device)
        normalized_proprio = torch.from_numpy(normalize_proprio(state, stats)).float()[None].to(device)
        meter = flops.Meter(sync=self.profile)
        with flops.metering(meter):
            normalized = self.model.predict(pixel_values, input_ids, normalized_proprio)
        chunk = unnormalize_chunk(normalized[0].float().cpu().numpy(), stats)
        self.last = ChunkRecord(self.step, chunk, (time.perf_counter() - start) * 1000.0, meter.total,
                                dict(meter.flops), dict(meter.ms))
        self.step += 1
        return chunk
