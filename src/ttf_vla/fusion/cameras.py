"""TTF over several cameras of one episode stream (OpenVLA-OFT: the third-person view and the wrist).

The paper has one camera. With two, each camera keeps what TTF keeps for one: its own previous frame, its own
fused tokens, its own relevance scores, so its masks follow its own motion (the wrist view moves with the
hand, the third-person view mostly does not). One `TemporalFusion` per camera, stepped together: keyframes
fall on the same steps. The attention top-k is per camera (config.topk_scope ``camera``: the k most relevant
patches of each camera) or ``joint`` (the k x cameras most relevant of all the fused cameras' patches
together). config.cameras may leave a camera out of the fusion: it is recomputed at every step (its own
`TemporalFusion` with K = 1, so its statistics still count its slots).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import torch

from .config import TTFConfig
from .detectors import joint_topk_masks
from .state import FusionStats, FusionStep, TemporalFusion


class CameraFusion:
    """One episode stream's TTF over named cameras, each with named token groups ("towers")."""

    def __init__(self, config: TTFConfig, cameras: Sequence[str], keep_history: bool = False):
        if not cameras or len(set(cameras)) != len(cameras):
            raise ValueError(f"cameras must be distinct names, got {list(cameras)}")
        fused = config.fused_cameras or tuple(cameras)
        unknown = sorted(set(fused) - set(cameras))
        if unknown:
            raise ValueError(f"TTF cameras={config.cameras!r} names {', '.join(unknown)}, which this stream lacks; "
                             f"its cameras: {', '.join(cameras)}")
        self.config = config
        self.fused = [name for name in cameras if name in fused]
        always_fresh = config.replace(keyframe=1)
        self.cameras = {name: TemporalFusion(config if name in fused else always_fresh, keep_history=keep_history)
                        for name in cameras}

    def reset(self) -> None:
        """Forget everything on every camera: the next step is step 0, a keyframe."""
        for fusion in self.cameras.values():
            fusion.reset()

    @property
    def step(self) -> int:
        return self.cameras[self.fused[0]].step

    @property
    def next_is_keyframe(self) -> bool:
        return self.cameras[self.fused[0]].next_is_keyframe

    @property
    def needs_attention(self) -> bool:
        return self.config.uses_attention

    def fuse(self, tokens: Mapping[str, Mapping[str, torch.Tensor]], pixels: Mapping[str, object]
             ) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, FusionStep]]:
        """`TemporalFusion.fuse` per camera: tokens {camera: {tower: [B, N, D]}}, pixels {camera: that camera's
        pixels (per tower or shared)}. Returns the fused tokens and each camera's FusionStep."""
        self._check_cameras(tokens, "tokens")
        self._check_cameras(pixels, "pixels")
        fused, steps = {}, {}
        for name, fusion in self.cameras.items():
            fused[name], steps[name] = fusion.fuse(tokens[name], pixels[name])
        return fused, steps

    def observe_attention(self, scores: Mapping[str, torch.Tensor]) -> None:
        """Each camera's relevance scores [B, N] from this step's forward; the next step's top-k follows topk_scope."""
        self._check_cameras(scores, "scores")
        names = self.fused
        if self.config.topk_scope == "joint":
            masks = joint_topk_masks([scores[n] for n in names], self.config.topk * len(names))
            for name, mask in zip(names, masks):
                self.cameras[name].observe_attention(scores[name], topk=mask)
        else:
            for name in names:
                self.cameras[name].observe_attention(scores[name])
        for name in set(self.cameras) - set(names):  # recomputed anyway; their scores are kept all the same
            self.cameras[name].observe_attention(scores[name])

    @property
    def stats(self) -> FusionStats:
        """All cameras together: one query per step (not per camera), every camera's slots; towers as camera.tower."""
        per_camera = self.stats_per_camera
        first = per_camera[self.fused[0]]
        return FusionStats(
            queries=first.queries,
            keyframes=first.keyframes,
            reused_slots=sum(s.reused_slots for s in per_camera.values()),
            total_slots=sum(s.total_slots for s in per_camera.values()),
            reused_per_tower={f"{camera}.{tower}": count for camera, s in per_camera.items()
                              for tower, count in s.reused_per_tower.items()},
        )

    @property
    def stats_per_camera(self) -> dict[str, FusionStats]:
        return {name: fusion.stats for name, fusion in self.cameras.items()}

    @property
    def history(self) -> list[dict[str, FusionStep]]:
        """Each step's FusionStep per camera (keep_history=True)."""
        return [dict(zip(self.cameras, steps)) for steps in zip(*(f.history for f in self.cameras.values()))]

    def _check_cameras(self, given: Mapping, what: str) -> None:
        if set(given) != set(self.cameras):
            raise ValueError(f"{what} name cameras {sorted(given)}; this stream has {sorted(self.cameras)}")
