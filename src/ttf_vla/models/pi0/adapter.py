"""Where TTF touches pi0 (`models.adapter`'s contract): each camera's SigLIP tokens, one prefix layer's attention.

1. **Vision tokens before the projector**: SigLIP's output per camera, {camera: {"siglip": [B, 256, width]}}, for
   the cameras that have an image (an absent camera is not fused: its slots are masked, as pi0 masks it); the
   pixels each camera's masks compare are SigLIP's own [-1, 1] input, or the camera's [0, 1] RGB image.
2. **One layer's attention as relevance**: that prefix layer's probabilities of the prompt's rows, averaged over
   the prompt's real tokens (never its padding), read at each camera's patches. The prefix is bidirectional, so
   the prompt's rows see every image; the suffix (the actions) is untouched, and a keyframe is the TTF-off step.
3. **The decoder over some positions** (`decoder_rows`, for ttf-kqv: `kv_reuse.py`): the prefix rows that run,
   embedded (the projector on their patches only), and their slots in the prefix; the skipped slots are the
   fused patches', whose K/V the episode's cache keeps. The suffix always reads the whole prefix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import torch

from ...fusion import TTFConfig
from ...measure import flops
from .gemma import PrefixCapture

TOWER = "siglip"  # the one token group per camera


@dataclass
class Pi0Inputs:
    """One batch's step inputs as TTF reads them: the present cameras' images {camera: [B, 3, H, W] in [-1, 1]},
    the prompt [B, L] and its mask, and {camera: [B, 3, H, W] in [0, 1]} for `pixel_space='rgb'`."""

    images: Mapping[str, torch.Tensor]
    lang_tokens: torch.Tensor
    lang_masks: torch.Tensor
    rgb: Mapping[str, torch.Tensor] | None = None
    masks: Mapping[str, torch.Tensor] | None = None  # {camera: [B] bool} for every slot (None: images' cameras real)

    def camera_masks(self, cameras) -> dict[str, torch.Tensor]:
        if self.masks is not None:
            return dict(self.masks)
        b, device = self.lang_tokens.shape[0], self.lang_tokens.device
        return {c: torch.full((b,), c in self.images, dtype=torch.bool, device=device) for c in cameras}


class Pi0Adapter:
    def __init__(self, model):
        self.model = model

    def vision_tokens(self, inputs: Pi0Inputs) -> dict[str, dict[str, torch.Tensor]]:
        """{camera: {"siglip": [B, N, width]}}: SigLIP's output before the projector, the cameras as one batch."""
        names = list(inputs.images)
        if not names:
            return {}
        model = self.model
        batch = inputs.images[names[0]].shape[0]
        stacked = torch.cat([inputs.images[n].to(model.dtype) for n in names])
        with flops.phase("vision"):
            tokens = model.vision.forward_features(stacked)
        return {n: {TOWER: t} for n, t in zip(names, tokens.split(batch))}

    def fusion_pixels(self, config: TTFConfig, inputs: Pi0Inputs, row: int) -> dict[str, torch.Tensor]:
        """Per camera, what stream `row`'s pixel detector compares: SigLIP's own input ([-1, 1]: mean = std = 0.5,
        the reference's units), or the camera's [0, 1] RGB image (pixel_space='rgb')."""
        images, rgb = inputs.images, inputs.rgb
        if config.pixel_space == "rgb":
            missing = [n for n in images if rgb is None or n not in rgb]
            if missing:
                raise ValueError(f"this TTF config compares [0, 1] RGB images (pixel_space='rgb'); pass rgb= with the "
                                 f"cameras {', '.join(missing)}")
            return {n: rgb[n][row : row + 1].to(images[n].device) for n in images}
        return {n: x[row : row + 1] for n, x in images.items()}

    def attention_capture(self, layer: int, inputs: Pi0Inputs, skipped: torch.Tensor | None = None) -> PrefixCapture:
        """Records prefix `layer`'s probabilities of the prompt's rows (after every camera slot; with `skipped`
        image slots left out of the pass, that many rows earlier)."""
        start = len(self.model.cameras) * self.model.config.num_patches - (0 if skipped is None else len(skipped))
        return PrefixCapture(layer, slice(start, start + inputs.lang_tokens.shape[1]))

    def decoder_rows(self, tokens: Mapping[str, Mapping[str, torch.Tensor]], inputs: Pi0Inputs,
                     skipped: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The prefix rows that run, embedded [B, S, width], and their slots [S] in the prefix (sorted): all, or all
        but the slots `skipped`, which must be image slots (the prompt always runs). The RoPE positions and the
        mask follow from the slots and the prefix's pad mask (`Pi0.prefill`)."""
        model = self.model
        total = len(model.cameras) * model.config.num_patches + inputs.lang_tokens.shape[1]
        slots = torch.arange(total, device=inputs.lang_tokens.device)
        keep = None
        if skipped is not None:
            images = len(model.cameras) * model.config.num_patches
            if skipped.numel() and (int(skipped.min()) < 0 or int(skipped.max()) >= images):
                raise ValueError(f"skipped rows must be image slots (0..{images - 1}): the prompt's rows always run")
            keep = torch.ones(total, dtype=torch.bool, device=slots.device)
            keep[skipped.to(slots.device)] = False
            slots = slots[keep]
        embeds, _ = model.embed_prefix(tokens, inputs.camera_masks(model.cameras), inputs.lang_tokens,
                                       inputs.lang_masks, keep)
        return embeds, slots

    def relevance(self, probs: torch.Tensor, inputs: Pi0Inputs, row: int, config: TTFConfig) -> dict[str, torch.Tensor]:
        """Stream `row`'s {camera: [1, N]} for the cameras it fused."""
        return self.scores(probs[row : row + 1], inputs.lang_masks[row : row + 1], list(inputs.images), config.max_text_rows)

    def scores(self, probs: torch.Tensor, lang_masks: torch.Tensor, cameras: list[str],
               max_text_rows: int | None = None) -> dict[str, torch.Tensor]:
        """{camera: [B, N]}: the captured prompt rows' probabilities [B, heads, L, prefix] averaged over heads and
        over the prompt's real tokens (its first `max_text_rows`; never padding), read at each camera's patches."""
        n = self.model.config.num_patches
        real = lang_masks.bool()
        if max_text_rows is not None:
            real = real & (torch.cumsum(real.long(), dim=1) <= max_text_rows)
        counts = real.sum(dim=1)
        if bool((counts == 0).any()):
            raise ValueError("a prompt has no real token: relevance reads the prompt's rows")
        weights = real.float() / counts[:, None].float()
        scores = torch.einsum("bl,blk->bk", weights, probs.float().mean(dim=1))
        slot = {name: i for i, name in enumerate(self.model.cameras)}
        return {c: scores[:, slot[c] * n : (slot[c] + 1) * n] for c in cameras}
