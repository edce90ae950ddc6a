"""Where TTF touches OpenVLA-OFT (`models.adapter`'s contract): OpenVLA's touch points, for several cameras.

1. **Vision tokens before the projector**, per camera and tower: each camera's DINOv2 and SigLIP features
   [B, 256, D]; the pixels each camera's masks compare are each tower's normalised input, or the camera's
   [0, 1] RGB image. Each camera is fused against its own previous frame (`fusion.CameraFusion`).
2. **Attention over the vision positions**: one decoder layer's probabilities, captured beside the fast
   kernel. Every row sees every row (bidirectional), so text-to-vision relevance reads the prompt's own rows
   (after BOS, the patches and the proprio token; never the placeholders after the prompt), and action mode
   the rows the action head reads. The scores over all cameras' patches are split per camera.
3. **The decoder over some positions**: the whole sequence is embedded, then only the rows not `skipped`
   enter the decoder (K/V reuse, `kv_reuse.py`: the others' K/V are the cache's, an approximation).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...fusion import FusionStep, TTFConfig, relevance_scores
from ..openvla.llama import AttentionCapture
from ..openvla.records import VISION_START
from ..openvla.vision import split_towers
from .layout import camera_names, split_images


@dataclass
class OFTStepOutput:
    actions: torch.Tensor  # [B, chunk, action_dim], normalised
    fusion: dict[str, FusionStep] | None  # each camera's FusionStep (None with TTF off)


@dataclass
class OFTInputs:
    """One batch's step inputs: pixel values [B, 6 * cameras, H, W] (the processor's output per camera,
    concatenated), each stream's prompt ids [L_i] (BOS first, ending with 29871), normalised proprio
    [B, proprio_dim], and [B, 3 * cameras, H, W] RGB for `pixel_space='rgb'`."""

    pixel_values: torch.Tensor
    prompts: list[torch.Tensor]
    proprio: torch.Tensor
    rgb: torch.Tensor | None = None

    def rows(self, rows: list[int]) -> "OFTInputs":
        return OFTInputs(self.pixel_values[rows], [self.prompts[i] for i in rows], self.proprio[rows],
                         None if self.rgb is None else self.rgb[rows])


class OFTAdapter:
    def __init__(self, model):
        self.model = model

    @property
    def cameras(self) -> tuple[str, ...]:
        return camera_names(self.model.config.num_images)

    def vision_tokens(self, inputs: OFTInputs) -> dict[str, dict[str, torch.Tensor]]:
        """{camera: {tower: [B, N, D]}}."""
        return dict(zip(self.cameras, self.model.image_features(inputs.pixel_values)))

    def fusion_pixels(self, config: TTFConfig, inputs: OFTInputs, row: int) -> dict:
        """Per camera, what stream `row`'s pixel detector compares: each tower's normalised input (the
        reference), or the camera's [0, 1] RGB image (`pixel_space='rgb'`; cameras in order in `rgb`)."""
        names = self.cameras
        pixel_values = inputs.pixel_values[row : row + 1]
        if config.pixel_space == "rgb":
            if inputs.rgb is None:
                raise ValueError("this TTF config compares [0, 1] RGB images (pixel_space='rgb'); pass rgb=")
            rgb = inputs.rgb[row : row + 1].to(pixel_values.device)
            if rgb.dim() != 4 or rgb.shape[1] != 3 * len(names):
                raise ValueError(f"rgb must be [B, {3 * len(names)}, H, W] ({len(names)} cameras), got {tuple(rgb.shape)}")
            return {name: rgb[:, 3 * i : 3 * i + 3] for i, name in enumerate(names)}
        images = split_images(pixel_values, self.model.config.num_images)
        return {name: split_towers(images[i]) for i, name in enumerate(names)}

    @property
    def prompt_start(self) -> int:
        """Sequence index of the first prompt token after BOS: after every camera's patches and the proprio token."""
        return VISION_START + self.model.config.num_vision_tokens + 1

    def attention_capture(self, layer: int, inputs: OFTInputs | None = None) -> AttentionCapture:
        return AttentionCapture(layer=layer, query_start=self.prompt_start)

    def relevance(self, probs: torch.Tensor, inputs: OFTInputs, row: int, config: TTFConfig) -> dict[str, torch.Tensor]:
        """Stream `row`'s relevance per camera, [1, N] each."""
        return self.scores(probs[row : row + 1], len(inputs.prompts[row]), config.attention_source, config.max_text_rows)

    def scores(self, probs: torch.Tensor, prompt_length: int, source: str = "text",
               max_text_rows: int | None = 35) -> dict[str, torch.Tensor]:
        """Per camera, relevance [B, N] from the captured rows [B, heads, Q, K] from the prompt on: the mean of
        the prompt's first `max_text_rows` rows (text), or of the rows the head reads (action)."""
        config = self.model.config
        prompt_rows = prompt_length - 1  # the ids after BOS
        if source == "action":
            rows = slice(prompt_rows - 1, prompt_rows - 1 + config.num_action_positions)
        else:
            rows = slice(0, prompt_rows if max_text_rows is None else min(max_text_rows, prompt_rows))
        scores = relevance_scores(probs, VISION_START, config.num_vision_tokens, rows)
        return dict(zip(self.cameras, scores.split(config.patches_per_image, dim=1)))

    def decoder_rows(self, tokens: dict[str, dict[str, torch.Tensor]], inputs: OFTInputs, skipped: torch.Tensor | None):
        """The embedded sequence's rows that enter the decoder and their positions: all, or all but `skipped`.
        Every stream of `inputs` has one prompt length (the decoder reads every row: padding would be read)."""
        lengths = {len(p) for p in inputs.prompts}
        if len(lengths) != 1:
            raise ValueError(f"one decoder forward takes prompts of one length, got lengths {sorted(lengths)}")
        model = self.model
        patches = model.vision_embeddings([tokens[name] for name in self.cameras])
        ids = torch.stack([torch.as_tensor(p, device=patches.device) for p in inputs.prompts])
        embeds = model.embed_sequence(ids, patches, inputs.proprio)
        positions = torch.arange(embeds.shape[1], device=embeds.device)
        if skipped is None:
            return embeds, positions
        keep = torch.ones(embeds.shape[1], dtype=torch.bool, device=embeds.device)
        keep[skipped.to(embeds.device)] = False
        return embeds[:, keep], positions[keep]
