"""pi0 as a policy: the third-person and wrist images, the 8-d proprio and an instruction -> a chunk of 50 actions.

Inputs as LeRobot's pi0 and openpi's LIBERO client prepare them (SPEC 15): each image resized with padding to
224 (`resize_with_pad`, black bars; a no-op on 224 x 224) and scaled to [-1, 1]; the state (eef position,
axis-angle, gripper qpos) normalised with the checkpoint's mean/std, then zero-padded to 32; the prompt by
`Pi0Tokenizer`. The chunk comes back in dataset units (the first 7 of 32 dims, un-normalised). The flow's noise
comes from the policy's own generator, seeded at construction and again at every `reset()`, so an episode's
chunks are reproducible whatever ran before it. openpi's LIBERO loop executes the first 5 (`replan_steps`).

pi0.5 (`config.pi05`): the state is normalised with the checkpoint's q01/q99 (QUANTILES, float32 as LeRobot), padded
to 32 and written into the prompt in 256 bins (`models.pi0.pi05`); the model gets no state tensor; the actions come
back through the same quantiles.

The checkpoint's third image slot (LeRobot's empty camera) is absent: masked, as pi0 masks it. TTF runs per
camera on SigLIP's tokens (`models.pi0.model`); `pi0_setting` says which settings pi0 runs. Under `ttf-kqv` the
fused patches' prefix rows keep the episode's cached K/V (`models.pi0.kv_reuse`, an approximation): such a policy
runs one stream, alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..measure import flops, timing
from ..fusion import CameraFusion, TTFConfig
from ..models.pi0 import Pi0Checkpoint, Pi0Config, Pi0KVReuse, pi05
from ..models.pi0.adapter import TOWER
from ..settings import InferenceSetting, parse_setting, with_checkpoint_defaults
from .base import EpisodePolicy, Observation, QueryRecord, check_observation, restart_on_failure, shared_model

CAMERAS = ("primary", "wrist")
# Our camera -> the image keys pi0 checkpoints give it: LeRobot's LIBERO datasets (image, image2), LIBERO's own
# names, openpi's (base_0_rgb, left_wrist_0_rgb).
CAMERA_KEYS = {
    "primary": ("observation.images.image", "observation.images.agentview_image", "observation.images.base_0_rgb"),
    "wrist": ("observation.images.image2", "observation.images.wrist_image", "observation.images.left_wrist_0_rgb"),
}
EXECUTE = 5  # openpi's examples/libero replan_steps
SEED = 0


def camera_keys(config: Pi0Config) -> dict[str, str]:
    """{our camera: the checkpoint's image key}; a clear error when the checkpoint names a camera otherwise."""
    found = {}
    for camera in CAMERAS:
        keys = [k for k in CAMERA_KEYS[camera] if k in config.image_keys]
        if len(keys) != 1:
            raise ValueError(f"this pi0 checkpoint's cameras are {', '.join(config.image_keys)}; the policy reads {camera} "
                             f"as exactly one of {', '.join(CAMERA_KEYS[camera])}")
        found[camera] = keys[0]
    return found


def pi0_setting(spec: TTFConfig | InferenceSetting | str | None, config: Pi0Config | None = None) -> InferenceSetting:
    """What `spec` means on pi0: `off`, plain TTF (presets with overrides; per camera) or `ttf-kqv` (TTF whose
    fused patches keep their prefix K/V), reading attention at mid-depth (num_layers // 2, as OpenVLA's 15 of 32)
    when the label leaves the layer out. A clear error for what pi0 does not run."""
    setting = parse_setting(spec)
    label = setting.label or setting.kind
    if setting.vla_cache is not None:
        raise ValueError(f"setting {label!r} does not run on pi0: VLA-Cache drops rows inside OpenVLA's causal "
                         f"decoder by its layer schedule; pi0 runs off, the TTF presets and ttf-kqv")
    if setting.reuse_towers:
        raise ValueError(f"setting {label!r} does not run on pi0: towers=1 reuses K/V inside OpenVLA's vision "
                         f"towers, and pi0's SigLIP runs in full; use ttf-kqv (the prefix's K/V only)")
    if setting.kind not in ("off", "ttf", "ttf-kqv"):
        raise ValueError(f"setting {label!r} does not run on pi0; pi0 runs off, the TTF presets and ttf-kqv")
    if config is None or setting.ttf is None:
        return setting
    setting = with_checkpoint_defaults(setting, config.num_layers // 2)
    ttf = setting.ttf
    if ttf.uses_attention and ttf.attention_layer >= config.num_layers:
        raise ValueError(f"TTF attention_layer={ttf.attention_layer} but pi0's decoders have {config.num_layers} layers "
                         f"(0..{config.num_layers - 1})")
    if ttf.uses_attention and ttf.attention_source != "text":
        raise ValueError("pi0's TTF reads the prompt's rows of a prefix layer: attention_source must be 'text'")
    if ttf.num_patches != config.num_patches:
        raise ValueError(f"TTF num_patches={ttf.num_patches} but this pi0 has {config.num_patches} patches per camera")
    fused = ttf.fused_cameras
    if fused is not None and not set(fused) <= set(CAMERAS):
        raise ValueError(f"setting {setting.label or 'TTF'!r} fuses cameras {'/'.join(fused)}; pi0's policy sees "
                         f"{', '.join(CAMERAS)}")
    return setting


def resize_with_pad(image: torch.Tensor, size: int) -> torch.Tensor:
    """[B, 3, H, W] in [0, 1] -> [B, 3, size, size]: bilinear to fit, aspect kept, centred on black (LeRobot's
    resize_with_pad_torch; it pads -1 in [0, 1] units, below black, where openpi's client pads black: we pad black)."""
    h, w = image.shape[-2:]
    if (h, w) == (size, size):
        return image
    ratio = max(w / size, h / size)
    rh, rw = int(h / ratio), int(w / ratio)
    resized = F.interpolate(image, size=(rh, rw), mode="bilinear", align_corners=False).clamp(0.0, 1.0)
    top, left = (size - rh) // 2, (size - rw) // 2
    return F.pad(resized, (left, size - rw - left, top, size - rh - top), value=0.0)


@dataclass
class PreparedQuery:
    images: dict  # {image key: [1, 3, 224, 224] in [-1, 1]}
    rgb: dict  # {image key: [1, 3, 224, 224] in [0, 1]}
    tokens: torch.Tensor  # [1, 48] (pi0.5: [1, 200])
    mask: torch.Tensor  # [1, 48]
    state: torch.Tensor | None  # [1, 32] normalised, padded (pi0.5: None, the prompt carries it)
    noise: torch.Tensor  # [1, 50, 32]


class Pi0Policy(EpisodePolicy):
    """pi0 with optional TTF (a mask per camera)."""

    def __init__(self, checkpoint: Pi0Checkpoint, setting: TTFConfig | InferenceSetting | str | None = None,
                 keep_history: bool = False, seed: int = SEED):
        self.checkpoint = checkpoint
        self.model = checkpoint.model
        config = self.model.config
        self.setting = pi0_setting(setting, config)
        self.keys = camera_keys(config)
        self.cameras = CAMERAS
        self.proprio_dim = config.state_dim
        self.chunk_size = config.chunk_size
        self.action_dim = config.action_dim
        self.execute = min(EXECUTE, config.n_action_steps)
        self.slots_per_query = len(CAMERAS) * config.num_patches
        ttf = self.setting.ttf
        if ttf is not None:  # CameraFusion names the checkpoint's keys, as the model's tokens do
            if ttf.fused_cameras is not None:
                ttf = ttf.replace(cameras="/".join(self.keys[c] for c in ttf.fused_cameras))
            self.fusion = CameraFusion(ttf, [self.keys[c] for c in CAMERAS], keep_history)
        else:
            self.fusion = None
        self.reuse = Pi0KVReuse() if self.setting.kv_reuse else None  # the episode's prefix cache (ttf-kqv)
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        self.profile = False  # True: phase times wait for the GPU at phase boundaries (costs syncs)
        self.step = 0
        self.episode_flops = 0
        self.last: QueryRecord | None = None

    @property
    def batchable(self) -> bool:
        """Whether `infer_batch` can run this policy's next query with others: ttf-kqv keeps one prefix cache per
        stream and runs alone (unless TTF is switched off for the call)."""
        return self.reuse is None or not self._ttf_enabled

    @property
    def stats_per_camera(self):
        """By the policy's camera names (the TTF state names the checkpoint's image keys, as the model's tokens)."""
        per_key = super().stats_per_camera
        if self.fusion is None:
            return per_key
        return {camera: per_key[key] for camera, key in self.keys.items()}

    def reset(self) -> None:
        super().reset()
        if self.reuse is not None:
            self.reuse.reset()
        self.generator.manual_seed(self.seed)

    def infer(self, observation: Observation) -> np.ndarray:
        """[chunk, action_dim] in dataset units from the two cameras' images, the raw proprio and the instruction."""
        return self.infer_batch([self], [observation])[0]

    @staticmethod
    def infer_batch(policies: list["Pi0Policy"], observations: list[Observation]) -> list[np.ndarray]:
        for policy, observation in zip(policies, observations):
            check_observation(policy, observation)
        model = shared_model(policies)
        alone = [p.setting.label or p.setting.kind for p in policies if not p.batchable]
        if alone and len(policies) > 1:
            raise ValueError(f"{', '.join(sorted(set(alone)))} keeps a prefix cache per stream and does not batch: call "
                             f"infer() per policy")
        reuse = policies[0].reuse if alone else None
        start = timing.clock(model.device)
        prepared = [p._prepare(o) for p, o in zip(policies, observations)]
        cat = lambda get: {k: torch.cat([get(q)[k] for q in prepared]) for k in get(prepared[0])}  # noqa: E731
        meter = flops.Meter(sync=any(p.profile for p in policies))
        with restart_on_failure(policies), flops.metering(meter):
            out = model.step(cat(lambda q: q.images), None, torch.cat([q.tokens for q in prepared]),
                             torch.cat([q.mask for q in prepared]),
                             None if prepared[0].state is None else torch.cat([q.state for q in prepared]),
                             torch.cat([q.noise for q in prepared]),
                             [p.fusion if p._ttf_enabled else None for p in policies] if reuse is None else policies[0].fusion,
                             cat(lambda q: q.rgb), reuse=reuse)
        ms = (timing.clock(model.device) - start) * 1000.0
        return [p._finish(out, row, ms, meter, len(policies)) for row, p in enumerate(policies)]

    def _prepare(self, observation: Observation) -> PreparedQuery:
        """Everything before the forward (and every input check); the noise is drawn last, so a refused query
        leaves the generator where it was."""
        if observation.unnorm_key is not None:
            raise ValueError(f"pi0 checkpoints carry one set of statistics (LeRobot's processor files), so unnorm_key "
                             f"{observation.unnorm_key!r} names nothing; pass None")
        c, device = self.model.config, self.model.device
        proprio = np.asarray(observation.proprio, dtype=np.float64)
        if proprio.shape != (c.state_dim,) or not np.all(np.isfinite(proprio)):
            raise ValueError(f"proprio must be {c.state_dim} finite values (eef position, axis-angle, gripper qpos), got "
                             f"shape {proprio.shape}")
        stats = self.checkpoint.stats["observation.state"]
        if c.pi05:
            padded = np.zeros(c.max_state_dim, dtype=np.float32)  # LeRobot pads after normalising, then bins
            padded[: c.state_dim] = pi05.quantile_normalise(proprio, stats, self.checkpoint.eps)
            state = None
        else:
            state = torch.zeros(1, c.max_state_dim)
            state[0, : c.state_dim] = torch.from_numpy((proprio - stats["mean"]) / (stats["std"] + self.checkpoint.eps))
        images, rgb = {}, {}
        for camera in CAMERAS:
            image = np.asarray(observation.images[camera])
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(f"the {camera} image must be [H, W, 3] uint8, got {image.dtype} {image.shape}")
            x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
            x = resize_with_pad(x, c.image_size)
            rgb[self.keys[camera]] = x.to(device)
            images[self.keys[camera]] = (x * 2.0 - 1.0).to(device)
        if c.pi05:
            tokens, mask = self.checkpoint.tokenizer.encode(observation.instruction, states=padded)
        else:
            tokens, mask = self.checkpoint.tokenizer.encode(observation.instruction)
        noise = torch.randn(1, c.chunk_size, c.max_action_dim, generator=self.generator)
        return PreparedQuery(images, rgb, tokens.to(device), mask.to(device), None if state is None else state.to(device),
                             noise.to(device))

    def _finish(self, out, row: int, ms: float, meter: flops.Meter, batch: int) -> np.ndarray:
        c = self.model.config
        stats = self.checkpoint.stats["action"]
        if c.pi05:
            chunk = pi05.quantile_unnormalise(out.actions[row, :, : c.action_dim].float().cpu().numpy(), stats,
                                              self.checkpoint.eps)
        else:
            actions = out.actions[row, :, : c.action_dim].double().cpu().numpy()
            chunk = actions * stats["std"] + stats["mean"]
        self.last = self._record(out, row, chunk, ms, meter, batch)
        self.episode_flops += self.last.flops
        self.step += 1
        return chunk

    def _record(self, out, row: int, chunk: np.ndarray, ms: float, meter: flops.Meter, batch: int) -> QueryRecord:
        n = self.model.config.num_patches
        names = {key: camera for camera, key in self.keys.items()}
        steps = out.fusion if isinstance(out.fusion, dict) else out.fusion[row] if out.fusion is not None else None
        if steps is not None:
            recompute = {f"{names[key]}.{TOWER}": torch.nonzero(step.recompute[TOWER][0]).flatten().tolist()
                         for key, step in steps.items()}
            keyframe = all(step.is_keyframe for step in steps.values())
        else:
            recompute, keyframe = {f"{camera}.{TOWER}": list(range(n)) for camera in CAMERAS}, False
        prefix = self.model.config.prefix_length
        reuse = self.reuse if self._ttf_enabled else None
        skipped = [] if reuse is None or reuse.skipped is None else reuse.skipped.tolist()
        return QueryRecord(self.step, keyframe, chunk, {g: n - len(v) for g, v in recompute.items()}, recompute, ms,
                           meter.total // batch, {k: v // batch for k, v in meter.flops.items()}, dict(meter.ms), batch,
                           kv_reused=skipped, prefill_rows=prefix - len(skipped))
