"""OpenVLA as a policy: one image and an instruction -> one action (`infer`: a chunk of one); TTF, VLA-Cache
and ttf-kqv state live per policy. `act(image, instruction, unnorm_key)` is the family's own call."""

from __future__ import annotations

import numpy as np
import torch

from ..measure import flops, timing
from ..fusion import TemporalFusion, TTFConfig
from ..models.openvla.actions import ACTION_DIM, ActionTokenizer, resolve_unnorm_key, unnormalize
from ..models.openvla.adapter import pad_prompts
from ..models.openvla.checkpoint import Checkpoint
from ..models.openvla.config import OpenVLAConfig
from ..models.openvla.model import check_setting_fits
from ..models.openvla.reuse import ReuseState, reuse_step
from ..models.openvla.vision import TOWERS
from ..reuse import ImportanceFusion
from ..settings import InferenceSetting, with_checkpoint_defaults
from .base import EpisodePolicy, Observation, QueryRecord, check_observation, restart_on_failure, shared_model

PRIMARY = "primary"


def setting_for(spec: TTFConfig | InferenceSetting | str | None, config: OpenVLAConfig,
                cameras: tuple[str, ...] = (PRIMARY,)) -> InferenceSetting:
    """What `spec` means on a model of `config` that sees `cameras`: a label that leaves out the attention
    layer or VLA-Cache's reuse layers gets the checkpoint's own (models not 32 layers deep state them). A
    clear error if the setting does not fit the model; needs only the config, so evaluations check settings
    up front."""
    setting = with_checkpoint_defaults(spec, config.ttf_attention_layer, config.vla_cache_reuse_layers)
    check_setting_fits(config, setting)
    fused = setting.ttf.fused_cameras if setting.ttf is not None else None
    if fused is not None and (len(cameras) == 1 or not set(fused) <= set(cameras)):
        raise ValueError(f"setting {setting.label or 'TTF'!r} fuses cameras {'/'.join(fused)}, but this model sees "
                         f"{', '.join(cameras)}: cameras= chooses among several (OpenVLA-OFT: primary, wrist)")
    return setting


class OpenVLAPolicy(EpisodePolicy):
    """OpenVLA with optional TTF, VLA-Cache, or both, or ttf-kqv. Several policies can share one loaded
    checkpoint (same weights); each keeps its own episode state.

    setting: a label (`off`, a TTF preset, `vla-cache`, `vla-cache+ttf`, `ttf-kqv`, each with `:key=value`
        overrides; see `ttf_vla.settings`), a TTFConfig, an InferenceSetting, or None (off). `ttf=` is
        accepted for it too, its name in earlier releases.
    """

    cameras = (PRIMARY,)
    proprio_dim = 0
    chunk_size = 1
    action_dim = ACTION_DIM
    execute = 1  # OpenVLA's LIBERO protocol: a query per step

    def __init__(
        self, checkpoint: Checkpoint, setting: TTFConfig | InferenceSetting | str | None = None, keep_history: bool = False,
        *, ttf: TTFConfig | InferenceSetting | str | None = None,
    ):
        if ttf is not None:
            if setting is not None:
                raise TypeError("pass the setting once: setting= (ttf= is its earlier name)")
            setting = ttf
        self.checkpoint = checkpoint
        self.model = checkpoint.model
        self.setting = setting_for(setting, self.model.config)
        s = self.setting
        if s.ttf is None:
            self.fusion = None
        elif s.vla_cache is not None:
            self.fusion = ImportanceFusion(s.ttf, s.vla_cache, keep_history=keep_history)
        else:
            self.fusion = TemporalFusion(s.ttf, keep_history=keep_history)
        self.reuse = ReuseState(s) if s.reuses_kv else None
        self.profile = False  # True: phase times wait for the GPU at phase boundaries (costs syncs)
        self.actions = ActionTokenizer(self.model.config.n_action_bins, vocab_base=self.model.config.pad_token_id)
        self.step = 0
        self.episode_flops = 0  # every query's since reset(): load cannot move it, unlike the clock
        self.last: QueryRecord | None = None

    @property
    def ttf_config(self) -> TTFConfig | None:
        return None if self.fusion is None else self.fusion.config

    @property
    def slots_per_query(self) -> int:
        return len(TOWERS) * self.model.num_patches

    @property
    def batchable(self) -> bool:
        """Whether `infer_batch` can run this policy's next query with others: the reuse settings (ttf-kqv,
        VLA-Cache) keep one decoder cache per stream and run alone."""
        return self.reuse is None or not self._ttf_enabled

    def infer(self, observation: Observation) -> np.ndarray:
        """[1, 7]: the action of one query, as a chunk of one."""
        check_observation(self, observation)
        return self.act(observation.images[PRIMARY], observation.instruction, observation.unnorm_key)[None]

    @staticmethod
    def infer_batch(policies: list["OpenVLAPolicy"], observations: list[Observation]) -> list[np.ndarray]:
        for policy, observation in zip(policies, observations):
            check_observation(policy, observation)
        actions = act_batch(policies, [o.images[PRIMARY] for o in observations], [o.instruction for o in observations],
                            [o.unnorm_key for o in observations])
        return [action[None] for action in actions]

    def reset(self) -> None:
        """Start a new episode: the next query is step 0 (a keyframe), with no decoder cache kept."""
        super().reset()
        if self.reuse is not None:
            self.reuse.reset()

    def act(self, image, instruction: str, unnorm_key: str | None = None) -> np.ndarray:
        """The action of one query: the model's one step path (a batch of one), or the reuse settings' step."""
        reuse = self.reuse if self._ttf_enabled else None
        if reuse is None:
            return act_batch([self], [image], [instruction], [unnorm_key])[0]
        start = timing.clock(self.model.device)
        stats, prompt, processed = self._prepare(image, instruction, unnorm_key)
        meter = flops.Meter(sync=self.profile)
        with restart_on_failure([self]):
            pixel_values = processed.pixel_values.to(self.model.device)
            input_ids = torch.tensor([prompt], device=self.model.device)
            with flops.metering(meter):
                out = reuse_step(self.model, pixel_values, input_ids, self.fusion, processed.rgb, reuse)
        ms = (timing.clock(self.model.device) - start) * 1000.0  # after the device finished the step
        return self._finish(out, stats, len(prompt), ms, meter)

    def _prepare(self, image, instruction: str, unnorm_key: str | None):
        """What a query needs before the model: the statistics, the prompt ids, the processed image."""
        stats = self.checkpoint.norm_stats[resolve_unnorm_key(self.checkpoint.norm_stats, unnorm_key)]
        return stats, self.checkpoint.tokenizer.prompt_ids(instruction), self.checkpoint.processor(image)

    def _finish(self, out, stats: dict, prompt_length: int, ms: float, meter: flops.Meter, batch: int = 1) -> np.ndarray:
        """The action of a model step, and its QueryRecord (`batch` > 1: the batch's time, its FLOPs shared)."""
        token_ids = out.token_ids[0].tolist()
        action = unnormalize(self.actions.decode(token_ids), stats)
        n = self.model.num_patches
        if out.fusion is not None:
            recompute = {t: torch.nonzero(m[0]).flatten().tolist() for t, m in out.fusion.recompute.items()}
            keyframe = out.fusion.is_keyframe
        else:
            recompute = {t: list(range(n)) for t in TOWERS}
            keyframe = False
        self.last = QueryRecord(
            step=self.step,
            is_keyframe=keyframe,
            actions=np.asarray(action)[None],
            token_ids=token_ids,
            reused={t: n - len(v) for t, v in recompute.items()},
            recompute=recompute,
            ms=ms,
            first_logits=out.first_logits[0].float().cpu(),
            flops=meter.total // batch,
            flops_by_phase={phase: value // batch for phase, value in meter.flops.items()},
            phase_ms=dict(meter.ms),
            kv_reused=out.reuse.kv_positions if out.reuse is not None else [],
            prefill_rows=out.reuse.prefill_rows if out.reuse is not None else prompt_length + n,
            batch=batch,
        )
        self.episode_flops += self.last.flops
        self.step += 1
        return action


def act_batch(policies: list[OpenVLAPolicy], images: list, instructions: list[str],
              unnorm_keys: list[str | None] | None = None) -> list[np.ndarray]:
    """One query of each policy (each its own episode stream and TTF state) in one batched forward of
    their shared model. The actions equal those of `act` per policy within float tolerance (tested);
    each QueryRecord has the batch's time and its share of the batch's FLOPs."""
    b = len(policies)
    unnorm_keys = [None] * b if unnorm_keys is None else list(unnorm_keys)
    if not b or len(images) != b or len(instructions) != b or len(unnorm_keys) != b:
        raise ValueError(f"act_batch needs one image, instruction and unnorm key per policy: got {b} policies, "
                         f"{len(images)} images, {len(instructions)} instructions, {len(unnorm_keys)} keys")
    model = shared_model(policies)
    start = timing.clock(model.device)
    alone = [p.setting.label or p.setting.kind for p in policies if not p.batchable]
    if alone:
        raise ValueError(f"{', '.join(sorted(set(alone)))} keep a decoder cache per stream and do not batch: call act() per policy")
    prepared = [p._prepare(image, text, key) for p, image, text, key in zip(policies, images, instructions, unnorm_keys)]
    input_ids, lengths = pad_prompts([prompt for _, prompt, _ in prepared], model.config.pad_token_id, model.device)
    fusions = [p.fusion if p._ttf_enabled else None for p in policies]
    rgbs = [processed.rgb for _, _, processed in prepared]
    meter = flops.Meter(sync=any(p.profile for p in policies))
    with restart_on_failure(policies):
        pixel_values = torch.cat([processed.pixel_values for _, _, processed in prepared]).to(model.device)
        rgb = torch.cat(rgbs) if all(r is not None for r in rgbs) else None
        with flops.metering(meter):
            outs = model.step_batch(pixel_values, input_ids, lengths, fusions, rgb=rgb)
    ms = (timing.clock(model.device) - start) * 1000.0
    return [p._finish(out, stats, len(prompt), ms, meter, batch=b) for p, out, (stats, prompt, _) in zip(policies, outs, prepared)]
