"""pi0 in plain PyTorch: SigLIP (timm), the projector, PaliGemma's Gemma and the action expert, flow matching.

One query (`step`), SPEC 15:

    prefix  [camera 0: 256 image tokens] [camera 1] [camera 2] [prompt: up to 48 tokens, x sqrt(width)]
            bidirectional; a masked camera's slots and the prompt's padding are masked out; computed once into
            a K/V cache
    suffix  [state token] [50 action tokens: action_in_proj(x_t) ++ time embedding -> MLP]
            the state sees the prefix and itself, the actions the prefix, the state and each other; run once per
            Euler step (10, t = 1 -> 0) reading the cache; v = action_out_proj of the action rows, x += dt * v

pi0.5 (`config.pi05`, `pi05.py`): the same prefix and cache; the suffix is the actions alone, and the expert's norms
are adaptive, conditioned on the time; the state comes in the prompt (`state=None`).

Positions are cumsum(pad mask) - 1 over prefix then suffix. Where TTF touches it (`adapter.py`, `models.adapter`'s
contract): the SigLIP tokens before the projector, per camera, the pixels each camera's masks compare, and one
prefix layer's attention from the prompt's real tokens to each camera's patches. The suffix is untouched, so a
keyframe equals the TTF-off step exactly. Under ttf-kqv (`kv_reuse.py`) the fused patches' rows also skip the
prefix, their K/V kept from the episode's cache.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import timm
import torch
import torch.nn.functional as F
from torch import nn

from ...fusion import CameraFusion, FusionStep
from ...measure import flops
from ..adapter import check_streams, fuse_streams, observe_streams
from .adapter import TOWER, Pi0Adapter, Pi0Inputs
from . import pi05
from .config import Pi0Config
from .gemma import GemmaStack, PrefixCache, PrefixCapture, attention_mask_2d, joint_layers
from .kv_reuse import Pi0KVReuse, reuse_step
from .timesteps import time_embedding
SIGLIP_ID = "vit_so400m_patch14_siglip_224"
SUFFIX_MODULES = ("state_proj", "action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out")


@dataclass
class Pi0StepOutput:
    actions: torch.Tensor  # [B, chunk, max_action_dim], normalised (the first action_dim are the dataset's)
    # each fused camera's FusionStep: one dict for one TTF state, a list (None per row without) for one per row
    fusion: dict[str, FusionStep] | list[dict[str, FusionStep] | None] | None


def siglip_tower(config: Pi0Config) -> nn.Module:
    """SigLIP as timm builds So400m/14, sized by the config; its final norm is HF's post_layernorm (PaliGemma reads
    the last hidden state, no pooling head)."""
    v = config.vision
    return timm.create_model(SIGLIP_ID, pretrained=False, num_classes=0, global_pool="", img_size=config.image_size,
                             patch_size=v.patch_size, embed_dim=v.width, depth=v.depth, num_heads=v.num_heads,
                             mlp_ratio=(v.mlp_dim + 0.5) / v.width)  # timm takes int(width * ratio) units


class Pi0(nn.Module):
    def __init__(self, config: Pi0Config):
        super().__init__()
        self.config = config
        c = config
        self.vision = siglip_tower(c)
        self.projector = nn.Linear(c.vision.width, c.paligemma.width)
        self.language = GemmaStack(c.paligemma, c.rms_norm_eps, c.vocab_size)
        width = c.expert.width
        self.expert = GemmaStack(c.expert, c.rms_norm_eps, cond_dim=width if c.pi05 else None)
        if not c.pi05:
            self.state_proj = nn.Linear(c.max_state_dim, width)
        self.action_in_proj = nn.Linear(c.max_action_dim, width)
        self.action_out_proj = nn.Linear(width, c.max_action_dim)
        if c.pi05:  # the time conditions the norms instead of joining the action tokens
            self.time_mlp_in = nn.Linear(width, width)
            self.time_mlp_out = nn.Linear(width, width)
        else:
            self.action_time_mlp_in = nn.Linear(2 * width, width)
            self.action_time_mlp_out = nn.Linear(width, width)
        flops.install_hooks(self)  # every Linear, the patch conv and timm's attention; joint attention counts itself
        self.ttf = Pi0Adapter(self)

    @property
    def suffix_modules(self) -> tuple[str, ...]:
        """The projections outside the two Gemmas (kept in fp32 as LeRobot keeps them)."""
        return pi05.SUFFIX_MODULES_PI05 if self.config.pi05 else SUFFIX_MODULES

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.config.image_keys

    @property
    def dtype(self) -> torch.dtype:
        return self.projector.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.projector.weight.device

    # ------------------------------------------------------------------------------------------ the query

    @torch.inference_mode()
    def step(self, images: Mapping[str, torch.Tensor], image_masks: Mapping[str, torch.Tensor] | None,
             lang_tokens: torch.Tensor, lang_masks: torch.Tensor, state: torch.Tensor, noise: torch.Tensor,
             fusion: CameraFusion | Sequence[CameraFusion | None] | None = None,
             rgb: Mapping[str, torch.Tensor] | None = None, reuse: Pi0KVReuse | None = None) -> Pi0StepOutput:
        """Normalised actions [B, chunk, max_action_dim] for one query of B rows.

        images {camera: [B, 3, H, W] in [-1, 1]} for the cameras that have one (the config's `image_keys`; a camera
        left out is absent: its slots are masked, as pi0 masks an empty camera); image_masks {camera: [B] bool} (None:
        every given image is real); lang_tokens / lang_masks [B, L] (the prompt, right-padded); state [B,
        max_state_dim] normalised and padded (pi0.5: None, its prompt carries the state); noise [B, chunk,
        max_action_dim]; rgb {camera: [B, 3, H, W] in [0, 1]} for a TTF config that compares RGB images.

        fusion: one episode stream's TTF state (a `CameraFusion`, B = 1), or one per row (a list of B, None for a row
        without TTF: B episode streams in one forward). A state fuses the cameras present in its row (an absent
        camera is not fused). The output's `fusion` is that state's {camera: FusionStep}, or the list of them.

        reuse: the episode's K/V-reuse state (ttf-kqv, one stream, with its `fusion`): the fused patches' prefix
        rows skip the prefix and keep the cache's K/V (`kv_reuse.reuse_step`, an approximation)."""
        present, masks = self._check_inputs(images, image_masks, lang_tokens, lang_masks, state, noise)
        b = lang_tokens.shape[0]
        if reuse is not None:
            if not isinstance(fusion, CameraFusion):
                raise ValueError("K/V reuse skips the rows of the tokens TTF fused: it needs one stream's TTF state "
                                 "(fusion= a CameraFusion)")
            self.check_fusion(fusion, present, masks)
            actions, steps = reuse_step(self, Pi0Inputs({c: images[c] for c in present}, lang_tokens, lang_masks, rgb,
                                                        masks), state, noise, fusion, reuse)
            return Pi0StepOutput(actions, steps)
        fusions = self._streams(fusion, b)
        layer = check_streams(fusions, b)
        for row, f in enumerate(fusions):
            if f is not None:
                self.check_fusion(f, present, {c: masks[c][row : row + 1] for c in present})
        inputs = Pi0Inputs({c: images[c] for c in present}, lang_tokens, lang_masks, rgb)
        tokens, steps = fuse_streams(self.ttf, inputs, self.ttf.vision_tokens(inputs), fusions)
        capture = self.ttf.attention_capture(layer, inputs) if layer is not None else None
        embeds, pad = self.embed_prefix(tokens, masks, lang_tokens, lang_masks)
        cache = self.prefill(embeds, pad, capture)
        actions = self.denoise(cache, pad, state, noise)
        if capture is not None and capture.probs is None:  # never fall back to recomputing everything (SPEC 3)
            raise RuntimeError(f"TTF reads layer {capture.layer}'s prefix attention probabilities, but none were "
                               f"captured; the next step's attention top-k has nothing to rank")
        observe_streams(self.ttf, inputs, capture, fusions)
        if fusion is None:
            return Pi0StepOutput(actions, None)
        return Pi0StepOutput(actions, steps[0] if isinstance(fusion, CameraFusion) else steps)

    def _streams(self, fusion, b: int) -> list[CameraFusion | None]:
        """One TTF state (or None) per row: one episode stream per row."""
        if fusion is None:
            return [None] * b
        if isinstance(fusion, CameraFusion):
            if b != 1:
                raise ValueError(f"one TTF state is one episode stream: pass one CameraFusion (or None) per row of the "
                                 f"batch of {b}")
            return [fusion]
        fusion = list(fusion)
        if len(fusion) != b or not all(f is None or isinstance(f, CameraFusion) for f in fusion):
            raise ValueError(f"fusion must be a CameraFusion, None, or one CameraFusion (or None) per row ({b}); got "
                             f"{len(fusion)} items")
        return fusion

    def check_fusion(self, fusion: CameraFusion, present: list[str], masks: Mapping[str, torch.Tensor]) -> None:
        c = fusion.config
        if c.num_patches != self.config.num_patches:
            raise ValueError(f"TTF num_patches={c.num_patches} but this pi0 has {self.config.num_patches} patches per camera")
        if c.uses_attention and c.attention_layer >= self.config.num_layers:
            raise ValueError(f"TTF attention_layer={c.attention_layer} but pi0's decoders have {self.config.num_layers} "
                             f"layers (0..{self.config.num_layers - 1})")
        if c.uses_attention and c.attention_source != "text":
            raise ValueError("pi0's TTF reads the prompt's rows of a prefix layer (attention_source='text'); the actions "
                             "attend to the prefix from the suffix, which this step does not capture")
        partial = [n for n in present if not bool(masks[n].all())]
        if set(fusion.cameras) != set(present) or partial:
            raise ValueError(f"the TTF state fuses cameras {sorted(fusion.cameras)}; this step has images of "
                             f"{sorted(n for n in present if n not in partial)} in its row: a camera is fused when its "
                             f"stream's row has its image (and every other TTF row of the batch too), an absent one is not")

    def embed_prefix(self, tokens: Mapping[str, Mapping[str, torch.Tensor]], masks: Mapping[str, torch.Tensor],
                     lang_tokens: torch.Tensor, lang_masks: torch.Tensor, keep: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, prefix, width] and its pad mask [B, prefix]: every camera slot in order (zeros where no camera ran:
        those slots are masked), then the prompt scaled by sqrt(width) (PaliGemma's; the images are not scaled).
        keep [prefix] bool (K/V reuse): only those rows are embedded (the projector runs on their patches alone);
        the pad mask is the whole prefix's."""
        b, n, width = lang_tokens.shape[0], self.config.num_patches, self.config.paligemma.width
        parts = []
        with flops.phase("projector"):
            for i, name in enumerate(self.cameras):
                rows = slice(None) if keep is None else keep[i * n : (i + 1) * n]
                if name in tokens:
                    parts.append(self.projector(tokens[name][TOWER][:, rows]))
                else:
                    parts.append(torch.zeros(b, n, width, dtype=self.dtype, device=lang_tokens.device)[:, rows])
        language = self.language.embed_tokens(lang_tokens) * math.sqrt(width)
        if keep is not None:
            language = language[:, keep[len(self.cameras) * n :]]
        return torch.cat(parts + [language], dim=1), self.prefix_pad(masks, lang_masks)

    def prefix_pad(self, masks: Mapping[str, torch.Tensor], lang_masks: torch.Tensor) -> torch.Tensor:
        """[B, prefix] bool: each camera slot's 256 rows real where its image is, then the prompt's real tokens."""
        b, n = lang_masks.shape[0], self.config.num_patches
        return torch.cat([masks[name][:, None].expand(b, n) for name in self.cameras] + [lang_masks.bool()], dim=1)

    def prefill(self, embeds: torch.Tensor, pad: torch.Tensor, capture: PrefixCapture | None = None,
                cache: PrefixCache | None = None, rows: torch.Tensor | None = None) -> PrefixCache:
        """The prefix through PaliGemma's Gemma, bidirectional over its real tokens; each layer's K/V cached. Its
        hidden states are never read (LeRobot computes and drops them), so the last layer stops at its K/V.

        K/V reuse: `embeds` are the rows at the prefix slots `rows` only, at their true positions; they update
        `cache` (an earlier query's) in place and attend to all of it, the other slots' K/V being that query's."""
        if (cache is None) != (rows is None):
            raise ValueError("prefill updates an earlier cache at some rows: pass both cache= and rows=, or neither")
        positions = torch.cumsum(pad.long(), dim=1) - 1
        mask = attention_mask_2d(pad, torch.zeros_like(pad, dtype=torch.long))
        if rows is None:
            cache = PrefixCache()
        else:
            positions, mask = positions[:, rows], mask[:, rows]
        with flops.phase("prefill"):
            joint_layers((self.language, self.expert), (embeds, None), positions, mask, self.config.rope_theta,
                         cache, write_cache=True, capture=capture, outputs=False, cache_rows=rows)  # only the K/V are read
        return cache

    def embed_suffix(self, state: torch.Tensor, x: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        """[B, 1 + chunk, expert width]: the state token, then each noisy action with the time embedding, through
        the action-time MLP (in the suffix projections' own dtype)."""
        dtype = self.state_proj.weight.dtype
        state_token = self.state_proj(state.to(dtype))[:, None]
        actions = self.action_in_proj(x.to(dtype))
        t = time_embedding(time, actions.shape[-1], self.config.min_period, self.config.max_period).to(dtype)
        h = torch.cat([actions, t[:, None].expand_as(actions)], dim=2)
        h = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(h)))
        return torch.cat([state_token, h], dim=1)

    def velocity(self, cache: PrefixCache, prefix_pad: torch.Tensor, state: torch.Tensor, x: torch.Tensor,
                 time: torch.Tensor) -> torch.Tensor:
        """v(x, t) [B, chunk, max_action_dim] in fp32: the suffix through the action expert, reading the prefix."""
        if self.config.pi05:
            return pi05.velocity(self, cache, prefix_pad, x, time)
        suffix = self.embed_suffix(state, x, time).to(self.expert.layers[0].self_attn.q_proj.weight.dtype)
        b, s = suffix.shape[:2]
        ar = torch.zeros(b, s, dtype=torch.long, device=suffix.device)
        ar[:, :2] = 1  # the state opens a block, the actions a second one (they see the state, not it them)
        suffix_pad = torch.ones(b, s, dtype=torch.bool, device=suffix.device)
        mask = torch.cat([prefix_pad[:, None, :].expand(b, s, -1), attention_mask_2d(suffix_pad, ar)], dim=2)
        positions = prefix_pad.long().sum(dim=1, keepdim=True) + torch.arange(s, device=suffix.device)[None]
        _, out = joint_layers((self.language, self.expert), (None, suffix), positions, mask, self.config.rope_theta, cache)
        rows = out[:, -self.config.chunk_size:]
        return self.action_out_proj(rows.to(self.action_out_proj.weight.dtype)).float()

    def denoise(self, cache: PrefixCache, prefix_pad: torch.Tensor, state: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Euler from t = 1 (noise) to 0 in num_inference_steps steps: x += dt * v(x, t), dt = -1 / steps; fp32."""
        steps = self.config.num_inference_steps
        dt = -1.0 / steps
        x = noise.float()
        b = x.shape[0]
        with flops.phase("suffix"):
            for i in range(steps):
                time = torch.full((b,), 1.0 + i * dt, dtype=torch.float32, device=x.device)
                x = x + dt * self.velocity(cache, prefix_pad, state, x, time)
        return x

    def _check_inputs(self, images, image_masks, lang_tokens, lang_masks, state, noise):
        c = self.config
        unknown = sorted(set(images) - set(self.cameras)) + sorted(set(image_masks or {}) - set(self.cameras))
        if unknown:
            raise ValueError(f"unknown camera {', '.join(unknown)}; this pi0 takes {', '.join(self.cameras)}")
        if lang_tokens.dim() != 2 or lang_masks.shape != lang_tokens.shape:
            raise ValueError(f"lang_tokens and lang_masks must be [B, L] alike, got {tuple(lang_tokens.shape)} and "
                             f"{tuple(lang_masks.shape)}")
        b = lang_tokens.shape[0]
        if c.pi05:
            if state is not None:
                raise ValueError("pi0.5 reads the state from its prompt (Pi0Tokenizer.encode(..., states=)); pass state=None")
        elif state is None or state.shape != (b, c.max_state_dim):
            raise ValueError(f"state must be [B={b}, {c.max_state_dim}] (normalised, zero-padded), got "
                             f"{None if state is None else tuple(state.shape)}")
        if noise.shape != (b, c.chunk_size, c.max_action_dim):
            raise ValueError(f"noise must be [B={b}, {c.chunk_size}, {c.max_action_dim}], got {tuple(noise.shape)}")
        size = c.image_size
        masks = {}
        for name in self.cameras:
            if name in images:
                image = images[name]
                if image.shape != (b, 3, size, size):
                    raise ValueError(f"image {name} must be [B={b}, 3, {size}, {size}] in [-1, 1], got {tuple(image.shape)}")
                given = (image_masks or {}).get(name)
                mask = torch.ones(b, dtype=torch.bool, device=image.device) if given is None else given.bool()
                if mask.shape != (b,):
                    raise ValueError(f"image_masks[{name!r}] must be [B={b}] bool, got {tuple(mask.shape)}")
            else:
                if image_masks is not None and name in image_masks and bool(image_masks[name].any()):
                    raise ValueError(f"image_masks marks camera {name} present, but images has none for it")
                mask = torch.zeros(b, dtype=torch.bool, device=lang_tokens.device)
            masks[name] = mask.to(lang_tokens.device)
        present = [n for n in self.cameras if bool(masks[n].any())]
        if not present:
            raise ValueError(f"no camera has an image; pi0 needs at least one of {', '.join(self.cameras)}")
        return present, masks
