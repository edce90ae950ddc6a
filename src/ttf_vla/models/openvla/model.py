"""OpenVLA in plain PyTorch: vision towers -> (TTF) -> projector -> Llama -> 7 greedy action tokens.

The model holds no episode state: TTF state (`TemporalFusion`) and reuse state (`ReuseState`: the
decoder cache and what VLA-Cache / ttf-kqv keep between steps) are passed in per call, so one set of
weights serves a baseline and any number of TTF streams side by side.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from ... import flops
from ...fusion import FusionStep, TemporalFusion, relevance_scores
from ...reuse import ImportanceFusion
from .actions import ACTION_DIM
from .config import OpenVLAConfig
from .llama import AttentionCapture, LlamaForCausalLM, generate_greedy
from .vision import TOWERS, FusedVisionBackbone, Projector

if TYPE_CHECKING:
    from ...reuse import InferenceSetting
    from .reuse import ReuseState, ReuseStep

VISION_START = 1  # sequence: [BOS] + patches + prompt tokens after BOS


@dataclass
class StepOutput:
    token_ids: torch.Tensor  # [B, 7] generated action tokens
    first_logits: torch.Tensor  # [B, vocab] logits that chose the first action token
    fusion: FusionStep | None  # what TTF did at this step (None with TTF off)
    reuse: "ReuseStep | None" = None  # what VLA-Cache / ttf-kqv reused (None without reuse)


def check_ttf_fits(config: OpenVLAConfig, ttf) -> None:
    """A clear error when a TTF config cannot apply to a model of `config`."""
    layers, patches = config.text.num_hidden_layers, config.num_patches
    if ttf.uses_attention and ttf.attention_layer >= layers:
        raise ValueError(f"TTF attention_layer={ttf.attention_layer} but this decoder has {layers} layers (0..{layers - 1})")
    if ttf.num_patches != patches:
        raise ValueError(f"TTF num_patches={ttf.num_patches} but this model has {patches} patches")


def check_setting_fits(config: OpenVLAConfig, setting: "InferenceSetting") -> None:
    """A clear error when a setting's TTF or VLA-Cache part cannot apply to a model of `config` (checked
    from the config alone, so an evaluation can check every setting before its first episode)."""
    if setting.ttf is not None:
        check_ttf_fits(config, setting.ttf)
    v = setting.vla_cache
    if v is None:
        return
    layers = config.text.num_hidden_layers
    for name, layer in [("attention_layer", v.attention_layer)] + [("reuse_layers", l) for l in v.reuse_layers]:
        if layer >= layers:
            raise ValueError(f"VLA-Cache {name} has layer {layer} but this decoder has {layers} layers (0..{layers - 1}); "
                             f"name layers that fit (e.g. vla-cache:layers=1/2) or use a checkpoint that states its own "
                             f"(config.json ttf_vla_reuse_layers)")
    if v.num_patches != config.num_patches:
        raise ValueError(f"VLA-Cache num_patches={v.num_patches} but this model has {config.num_patches} patches")
    if config.image_size % v.patch_size:
        raise ValueError(f"VLA-Cache patch_size={v.patch_size} does not tile the {config.image_size}-pixel image")


class OpenVLA(nn.Module):
    def __init__(self, config: OpenVLAConfig):
        super().__init__()
        self.config = config
        self.vision_backbone = FusedVisionBackbone(config)
        vision_dim = sum(self.vision_backbone.embed_dims.values())
        self.projector = Projector(vision_dim, config.text.hidden_size)
        self.language_model = LlamaForCausalLM(config.text)
        # FLOP counting for the modules we do not write ourselves (the decoder counts its own matmuls).
        flops.install_hooks(self.vision_backbone)
        flops.install_hooks(self.projector)

    @property
    def num_patches(self) -> int:
        return self.config.num_patches

    def check_fusion(self, fusion: TemporalFusion) -> None:
        """Fail early when a TTF config cannot apply to this architecture."""
        check_ttf_fits(self.config, fusion.config)

    def check_setting(self, setting: "InferenceSetting") -> None:
        """Fail early when a setting's TTF or VLA-Cache layers or patch grid do not fit this architecture."""
        check_setting_fits(self.config, setting)

    @torch.inference_mode()
    def step(
        self,
        pixel_values: torch.Tensor,
        input_ids: torch.Tensor,
        fusion: Any = None,
        rgb: torch.Tensor | None = None,
        reuse: "ReuseState | None" = None,
    ) -> StepOutput:
        """One policy query. `input_ids` [B, L] is the prompt with BOS first (see tokenizer.prompt_ids).

        fusion: per-episode TTF state (`TemporalFusion`, or `ImportanceFusion` for vla-cache+ttf).
        reuse: per-episode reuse state for VLA-Cache / ttf-kqv (see `models.openvla.reuse`).
        """
        if input_ids.dim() != 2 or input_ids.shape[1] < 2:
            raise ValueError(f"input_ids must be [B, L>=2] with BOS first, got {tuple(input_ids.shape)}")
        if pixel_values.shape[0] != input_ids.shape[0]:
            raise ValueError(f"batch sizes differ: pixel_values {pixel_values.shape[0]}, input_ids {input_ids.shape[0]}")
        pixel_values = pixel_values.to(self.dtype)
        if fusion is not None:
            self.check_fusion(fusion)
        if reuse is not None:
            from .reuse import reuse_step

            return reuse_step(self, pixel_values, input_ids, fusion, rgb, reuse)
        if isinstance(fusion, ImportanceFusion):
            raise ValueError("TTF on VLA-Cache (ImportanceFusion) runs with VLA-Cache: pass its ReuseState as reuse=")
        with flops.phase("vision"):
            features = self.vision_backbone(pixel_values)
        record = None
        if fusion is not None:
            features, record = fusion.fuse(features, self._fusion_pixels(fusion, pixel_values, rgb))
        with flops.phase("projector"):
            patches = self.projector(torch.cat([features[t] for t in TOWERS], dim=-1))
        embeds = self.embed_sequence(input_ids, patches)
        capture = None
        if fusion is not None and fusion.needs_attention:
            capture = AttentionCapture(layer=fusion.config.attention_layer, query_start=VISION_START + self.num_patches)
        token_ids, first_logits = generate_greedy(self.language_model, embeds, ACTION_DIM, capture=capture)
        if capture is not None:
            fusion.observe_attention(self._relevance(fusion, capture.probs))
        return StepOutput(token_ids, first_logits, record)

    def embed_sequence(self, input_ids: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        """[BOS] + projected patches + the prompt tokens after BOS: [B, 1 + N + L - 1, D]."""
        embed = self.language_model.embed
        return torch.cat([embed(input_ids[:, :1]), patches, embed(input_ids[:, 1:])], dim=1)

    def _fusion_pixels(self, fusion: TemporalFusion, pixel_values: torch.Tensor, rgb: torch.Tensor | None):
        if fusion.config.pixel_space == "rgb":
            if rgb is None:
                raise ValueError("this TTF config compares [0, 1] RGB images (pixel_space='rgb'); pass rgb=")
            return rgb.to(pixel_values.device)
        # The reference: each tower's mask on its own normalised input, as the model sees it.
        return {"dino": pixel_values[:, :3], "siglip": pixel_values[:, 3:]}

    def _relevance(self, fusion: TemporalFusion, probs: torch.Tensor) -> torch.Tensor:
        """probs: [B, heads, Q, K] for the query rows after the vision tokens (prompt positions 257..S-1)."""
        c = fusion.config
        return self.relevance(probs, c.attention_source, c.max_text_rows)

    def relevance(self, probs: torch.Tensor, source: str = "text", max_text_rows: int | None = 35) -> torch.Tensor:
        """Per-patch relevance [B, N] from captured probabilities of the rows after the vision tokens."""
        if source == "action":
            # The last prefill position: its output is the first action token.
            rows: slice | int = -1
        else:
            rows = slice(0, max_text_rows)
        return relevance_scores(probs, VISION_START, self.num_patches, rows)

    @property
    def dtype(self) -> torch.dtype:
        return self.projector.fc1.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.projector.fc1.weight.device
