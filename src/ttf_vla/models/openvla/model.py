"""OpenVLA in plain PyTorch: vision towers -> (TTF) -> projector -> Llama -> 7 greedy action tokens.

The model holds no episode state: TTF state (`TemporalFusion`) is passed in per call, so one set of
weights serves a baseline and any number of TTF streams side by side.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ...fusion import FusionStep, TemporalFusion, relevance_scores
from .actions import ACTION_DIM
from .config import OpenVLAConfig
from .llama import AttentionCapture, LlamaForCausalLM, generate_greedy
from .vision import TOWERS, FusedVisionBackbone, Projector

VISION_START = 1  # sequence: [BOS] + patches + prompt tokens after BOS


@dataclass
class StepOutput:
    token_ids: torch.Tensor  # [B, 7] generated action tokens
    first_logits: torch.Tensor  # [B, vocab] logits that chose the first action token
    fusion: FusionStep | None  # what TTF did at this step (None with TTF off)


class OpenVLA(nn.Module):
    def __init__(self, config: OpenVLAConfig):
        super().__init__()
        self.config = config
        self.vision_backbone = FusedVisionBackbone(config)
        vision_dim = sum(self.vision_backbone.embed_dims.values())
        self.projector = Projector(vision_dim, config.text.hidden_size)
        self.language_model = LlamaForCausalLM(config.text)

    @property
    def num_patches(self) -> int:
        return self.config.num_patches

    def check_fusion(self, fusion: TemporalFusion) -> None:
        """Fail early when a TTF config cannot apply to this architecture."""
        c = fusion.config
        layers = self.config.text.num_hidden_layers
        if c.uses_attention and c.attention_layer >= layers:
            raise ValueError(f"TTF attention_layer={c.attention_layer} but this decoder has {layers} layers (0..{layers - 1})")
        if c.num_patches != self.num_patches:
            raise ValueError(f"TTF num_patches={c.num_patches} but this model has {self.num_patches} patches")

    @torch.inference_mode()
    def step(
        self,
        pixel_values: torch.Tensor,
        input_ids: torch.Tensor,
        fusion: TemporalFusion | None = None,
        rgb: torch.Tensor | None = None,
    ) -> StepOutput:
        """One policy query. `input_ids` [B, L] is the prompt with BOS first (see tokenizer.prompt_ids)."""
        if input_ids.dim() != 2 or input_ids.shape[1] < 2:
            raise ValueError(f"input_ids must be [B, L>=2] with BOS first, got {tuple(input_ids.shape)}")
        if pixel_values.shape[0] != input_ids.shape[0]:
            raise ValueError(f"batch sizes differ: pixel_values {pixel_values.shape[0]}, input_ids {input_ids.shape[0]}")
        pixel_values = pixel_values.to(self.dtype)
        features = self.vision_backbone(pixel_values)
        record = None
        if fusion is not None:
            self.check_fusion(fusion)
            features, record = fusion.fuse(features, self._fusion_pixels(fusion, pixel_values, rgb))
        patches = self.projector(torch.cat([features[t] for t in TOWERS], dim=-1))

        embed = self.language_model.embed
        embeds = torch.cat([embed(input_ids[:, :1]), patches, embed(input_ids[:, 1:])], dim=1)
        capture = None
        if fusion is not None and fusion.needs_attention:
            capture = AttentionCapture(layer=fusion.config.attention_layer, query_start=VISION_START + self.num_patches)
        token_ids, first_logits = generate_greedy(self.language_model, embeds, ACTION_DIM, capture=capture)
        if capture is not None:
            fusion.observe_attention(self._relevance(fusion, capture.probs))
        return StepOutput(token_ids, first_logits, record)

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
        if c.attention_source == "action":
            # The last prefill position: its output is the first action token.
            rows: slice | int = -1
        else:
            rows = slice(0, c.max_text_rows)
        return relevance_scores(probs, VISION_START, self.num_patches, rows)

    @property
    def dtype(self) -> torch.dtype:
        return self.projector.fc1.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.projector.fc1.weight.device
