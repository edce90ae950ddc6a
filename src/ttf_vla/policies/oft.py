"""OpenVLA-OFT as a policy: two camera images, proprio and an instruction -> a chunk of actions.

`act_chunk(image, wrist_image, proprio, instruction, unnorm_key)` answers the chunk in dataset units (the
gripper in [0, 1], 1 = open, as OpenVLA's); the caller executes it open loop (LIBERO: all 8 actions) before
the next query. `reset()` starts an episode. The model is stateless; the policy keeps the episode's TTF state
(one per camera, `fusion.CameraFusion`), its count of queries and the last query's record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..measure import flops, timing
from ..fusion import CameraFusion, TTFConfig
from ..models.openvla.actions import resolve_unnorm_key
from ..models.openvla.vision import TOWERS
from ..models.oft import OFTCheckpoint, OFTConfig, normalize_proprio, unnormalize_chunk
from ..models.oft.layout import camera_names
from ..settings import InferenceSetting
from ..settings import parse_setting
from .base import EpisodePolicy, Observation, QueryRecord, check_observation, restart_on_failure, shared_model
from .openvla import setting_for


def oft_setting(spec: TTFConfig | InferenceSetting | str | None, config: OFTConfig | None = None) -> InferenceSetting:
    """What `spec` means on OpenVLA-OFT: `off` or plain TTF (presets with overrides; per camera), with the
    checkpoint's attention layer when the label leaves it out. A clear error for what OFT cannot run."""
    setting = parse_setting(spec)
    if setting.kind not in ("off", "ttf"):
        raise ValueError(f"setting {setting.label or setting.kind!r} does not run on OpenVLA-OFT: it reuses decoder K/V, "
                         f"and under OFT's bidirectional attention every position's K/V depends on the whole new "
                         f"sequence (docs/oft.md); OFT runs off and the TTF presets")
    # Per camera, TTF is OpenVLA's: the same checkpoint defaults and fit checks, on the VLA's config.
    return setting if config is None else setting_for(setting, config.vla, camera_names(config.num_images))


class OFTPolicy(EpisodePolicy):
    """OpenVLA-OFT with optional TTF (a mask per camera), with its reference's inputs: the third-person image,
    the wrist image and the 8-d proprio (eef position, axis-angle, finger joints), raw; the policy normalises
    the proprio with the checkpoint's statistics of `unnorm_key`, as the reference does."""

    def __init__(self, checkpoint: OFTCheckpoint, setting: TTFConfig | InferenceSetting | str | None = None,
                 keep_history: bool = False):
        self.checkpoint = checkpoint
        self.model = checkpoint.model
        self.setting = oft_setting(setting, self.model.config)
        config = self.model.config
        self.cameras = camera_names(config.num_images)
        self.proprio_dim = config.proprio_dim
        self.chunk_size = self.execute = config.chunk  # OFT's LIBERO protocol executes the whole chunk, open loop
        self.action_dim = config.action_dim
        self.slots_per_query = len(TOWERS) * config.num_vision_tokens
        self.fusion = CameraFusion(self.setting.ttf, self.cameras, keep_history) if self.setting.ttf is not None else None
        self.profile = False  # True: phase times wait for the GPU at phase boundaries (costs syncs)
        self.step = 0
        self.episode_flops = 0  # every query's since reset(): load cannot move it, unlike the clock
        self.last: QueryRecord | None = None

    @property
    def batchable(self) -> bool:
        return True  # no decoder cache across queries: every setting OFT runs batches

    def infer(self, observation: Observation) -> np.ndarray:
        """[chunk, 7]: the chunk of one query, from the two cameras' images and the raw proprio."""
        check_observation(self, observation)
        o = observation
        return self.act_chunk(*(o.images[c] for c in self.cameras), o.proprio, o.instruction, o.unnorm_key)

    @staticmethod
    def infer_batch(policies: list["OFTPolicy"], observations: list[Observation]) -> list[np.ndarray]:
        for policy, observation in zip(policies, observations):
            check_observation(policy, observation)
        cameras = policies[0].cameras
        return act_chunk_batch(policies, *([o.images[c] for o in observations] for c in cameras),
                               [o.proprio for o in observations], [o.instruction for o in observations],
                               [o.unnorm_key for o in observations])

    def act_chunk(self, image, wrist_image, proprio, instruction: str, unnorm_key: str | None = None) -> np.ndarray:
        """The chunk of one query: the model's one step path, with a batch of one."""
        return act_chunk_batch([self], [image], [wrist_image], [proprio], [instruction], [unnorm_key])[0]

    def _prepare(self, image, wrist_image, proprio, instruction: str, unnorm_key: str | None) -> "PreparedQuery":
        """Everything before the forward (and every input check): no TTF state changes here."""
        stats = self.checkpoint.norm_stats[resolve_unnorm_key(self.checkpoint.norm_stats, unnorm_key)]
        state = np.asarray(proprio, dtype=np.float64)
        if state.shape != (self.model.config.proprio_dim,) or not np.all(np.isfinite(state)):
            raise ValueError(f"proprio must be {self.model.config.proprio_dim} finite values (eef position, axis-angle, "
                             f"finger joints), got shape {state.shape}")
        prompt = self.checkpoint.tokenizer.prompt_ids(instruction)
        processed = [self.checkpoint.processor(image), self.checkpoint.processor(wrist_image)]
        device = self.model.device
        return PreparedQuery(
            stats=stats,
            pixel_values=torch.cat([p.pixel_values for p in processed], dim=1).to(device),
            rgb=torch.cat([p.rgb for p in processed], dim=1),
            input_ids=torch.tensor([prompt], device=device),
            proprio=torch.from_numpy(normalize_proprio(state, stats)).float()[None].to(device),
        )

    def _finish(self, out, prepared: "PreparedQuery", ms: float, meter: flops.Meter, batch: int = 1) -> np.ndarray:
        chunk = unnormalize_chunk(out.actions[0].float().cpu().numpy(), prepared.stats)
        self.last = self._record(out, chunk, ms, meter, batch)
        self.episode_flops += self.last.flops
        self.step += 1
        return chunk

    def _record(self, out, chunk: np.ndarray, ms: float, meter: flops.Meter, batch: int = 1) -> QueryRecord:
        n = self.model.config.patches_per_image
        groups = [f"{camera}.{tower}" for camera in camera_names(self.model.config.num_images) for tower in TOWERS]
        if out.fusion is not None:
            recompute = {f"{camera}.{tower}": torch.nonzero(mask[0]).flatten().tolist()
                         for camera, step in out.fusion.items() for tower, mask in step.recompute.items()}
            keyframe = all(step.is_keyframe for step in out.fusion.values())  # a camera left unfused always is
        else:
            recompute, keyframe = {group: list(range(n)) for group in groups}, False
        return QueryRecord(self.step, keyframe, chunk, {g: n - len(v) for g, v in recompute.items()}, recompute, ms,
                           meter.total // batch, {k: v // batch for k, v in meter.flops.items()}, dict(meter.ms), batch)


@dataclass
class PreparedQuery:
    stats: dict  # the unnorm key's statistics (action and proprio)
    pixel_values: torch.Tensor  # [1, 12, H, W]: both cameras
    rgb: torch.Tensor  # [1, 6, H, W]
    input_ids: torch.Tensor  # [1, L]
    proprio: torch.Tensor  # [1, proprio_dim], normalised


def act_chunk_batch(policies: list[OFTPolicy], images: list, wrist_images: list, proprios: list, instructions: list[str],
                    unnorm_keys: list[str | None] | None = None) -> list[np.ndarray]:
    """One query of each OFT policy (each its own episode stream and TTF state) with their shared model: the
    towers batched, the decoder once per prompt length. The chunks equal those of `act_chunk` per policy within
    float tolerance (tested); each QueryRecord has the batch's time and its share of the batch's FLOPs."""
    b = len(policies)
    unnorm_keys = [None] * b if unnorm_keys is None else list(unnorm_keys)
    if not b or not len(images) == len(wrist_images) == len(proprios) == len(instructions) == len(unnorm_keys) == b:
        raise ValueError(f"act_chunk_batch needs one image, wrist image, proprio, instruction and unnorm key per policy: "
                         f"got {b} policies, {len(images)}, {len(wrist_images)}, {len(proprios)}, {len(instructions)}, "
                         f"{len(unnorm_keys)}")
    model = shared_model(policies)
    start = timing.clock(model.device)
    prepared = [p._prepare(*query) for p, query in zip(policies, zip(images, wrist_images, proprios, instructions, unnorm_keys))]
    meter = flops.Meter(sync=any(p.profile for p in policies))
    with restart_on_failure(policies), flops.metering(meter):
        outs = model.step_batch(torch.cat([q.pixel_values for q in prepared]), [q.input_ids[0] for q in prepared],
                                torch.cat([q.proprio for q in prepared]),
                                [p.fusion if p._ttf_enabled else None for p in policies], torch.cat([q.rgb for q in prepared]))
    ms = (timing.clock(model.device) - start) * 1000.0
    return [p._finish(out, q, ms, meter, batch=b) for p, out, q in zip(policies, outs, prepared)]
