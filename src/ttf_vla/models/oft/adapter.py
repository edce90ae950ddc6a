"""Where TTF touches OpenVLA-OFT: the questions of `models/openvla/adapter.py`, answered for several cameras.

1. **Vision tokens before the projector**, per camera and tower (`camera_tokens`): each camera's DINOv2 and
   SigLIP features [B, 256, D], and the pixels each camera's masks compare (`fusion_pixels`: each tower's
   normalised input, or the camera's [0, 1] RGB image). Each camera is fused against its own previous frame
   (`fusion.CameraFusion`).
2. **Attention over the vision positions** (`attention_capture`, `relevance`): one decoder layer's
   probabilities, captured beside the fast kernel. Every row sees every row (bidirectional), so text-to-vision
   relevance reads the prompt's own rows (after BOS, the patches and the proprio token; never the
   placeholders after the prompt), and action mode the rows the action head reads. The scores over all
   cameras' patches are split per camera.
3. **Decoder rows** are all run, unless a `kv_reuse.KVReuse` is passed: then the patches fused in both
   towers of their camera skip the decoder, their K/V from the cache (an approximation: see that module).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...fusion import CameraFusion, FusionStep, TTFConfig, relevance_scores
from ..openvla.llama import AttentionCapture
from ..openvla.records import VISION_START
from ..openvla.vision import split_towers
from .kv_reuse import KVReuse
from .layout import camera_names, split_images


@dataclass
class OFTStepOutput:
    actions: torch.Tensor  # [B, chunk, action_dim], normalised
    fusion: dict[str, FusionStep] | None  # each camera's FusionStep (None with TTF off)


# ---------------------------------------------------------------------------------------------- 1


def camera_tokens(model, pixel_values: torch.Tensor) -> dict[str, dict[str, torch.Tensor]]:
    """{camera: {tower: [B, N, D]}}."""
    return dict(zip(camera_names(model.config.num_images), model.image_features(pixel_values)))


def fusion_pixels(model, config: TTFConfig, pixel_values: torch.Tensor, rgb: torch.Tensor | None) -> dict:
    """Per camera, what its pixel detector compares: each tower's normalised input (the reference), or the
    camera's [0, 1] RGB image (`pixel_space='rgb'`; `rgb` [B, 3 * cameras, H, W], cameras in order)."""
    names = camera_names(model.config.num_images)
    if config.pixel_space == "rgb":
        if rgb is None:
            raise ValueError("this TTF config compares [0, 1] RGB images (pixel_space='rgb'); pass rgb=")
        rgb = rgb.to(pixel_values.device)
        if rgb.dim() != 4 or rgb.shape[1] != 3 * len(names):
            raise ValueError(f"rgb must be [B, {3 * len(names)}, H, W] ({len(names)} cameras), got {tuple(rgb.shape)}")
        return {name: rgb[:, 3 * i : 3 * i + 3] for i, name in enumerate(names)}
    images = split_images(pixel_values, model.config.num_images)
    return {name: split_towers(images[i]) for i, name in enumerate(names)}


# ---------------------------------------------------------------------------------------------- 2


def prompt_start(model) -> int:
    """Sequence index of the first prompt token after BOS: after every camera's patches and the proprio token."""
    return VISION_START + model.config.num_vision_tokens + 1


def attention_capture(model, layer: int) -> AttentionCapture:
    return AttentionCapture(layer=layer, query_start=prompt_start(model))


def relevance(model, probs: torch.Tensor, prompt_length: int, source: str = "text",
              max_text_rows: int | None = 35) -> dict[str, torch.Tensor]:
    """Per camera, relevance [B, N] from the captured rows [B, heads, Q, K] from the prompt on: the mean of
    the prompt's first `max_text_rows` rows (text), or of the rows the head reads (action)."""
    prompt_rows = prompt_length - 1  # the ids after BOS
    if source == "action":
        rows = slice(prompt_rows - 1, prompt_rows - 1 + model.config.num_action_positions)
    else:
        rows = slice(0, prompt_rows if max_text_rows is None else min(max_text_rows, prompt_rows))
    scores = relevance_scores(probs, VISION_START, model.config.num_vision_tokens, rows)
    return dict(zip(camera_names(model.config.num_images), scores.split(model.config.patches_per_image, dim=1)))


# ---------------------------------------------------------------------------------------------- the step


def oft_ttf_step(model, pixel_values: torch.Tensor, input_ids: torch.Tensor, proprio: torch.Tensor,
                 fusion: CameraFusion | None, rgb: torch.Tensor | None = None, reuse: KVReuse | None = None) -> OFTStepOutput:
    """One OFT query with plain TTF (or none): towers, per-camera fusion, projector, the bidirectional
    decoder (with `reuse`, the fused patches' rows skipped), the action head, and the next step's relevance
    per camera."""
    if reuse is not None and fusion is None:
        raise ValueError("OFT K/V reuse skips the rows of the tokens TTF fused: it needs the TTF state (fusion=)")
    features = camera_tokens(model, pixel_values)
    steps = None
    if fusion is not None:
        features, steps = fusion.fuse(features, fusion_pixels(model, fusion.config, pixel_values, rgb))
    patches = model.vision_embeddings([features[name] for name in camera_names(model.config.num_images)])
    embeds = model.embed_sequence(input_ids, patches, proprio)
    capture = None
    if fusion is not None and fusion.needs_attention:
        capture = attention_capture(model, fusion.config.attention_layer)
    cache, rows = reuse.plan(model, steps, embeds) if reuse is not None else (None, None)
    actions = model.decode_actions(embeds, input_ids.shape[1], capture, cache, rows)
    if capture is not None:
        c = fusion.config
        fusion.observe_attention(relevance(model, capture.probs, input_ids.shape[1], c.attention_source, c.max_text_rows))
    return OFTStepOutput(actions, steps)


def oft_ttf_step_batch(model, pixel_values: torch.Tensor, prompts: list[torch.Tensor], proprio: torch.Tensor,
                       fusions: list[CameraFusion | None], rgb: torch.Tensor | None = None) -> list[OFTStepOutput]:
    """`oft_ttf_step` for B episode streams at once, one OFTStepOutput each: the towers and the projector run
    batched; each stream's TTF state fuses its own row; the decoder runs once per prompt length (every row
    sees every row, so padding would be read), each stream reading its own attention rows."""
    b = pixel_values.shape[0]
    if len(prompts) != b or len(fusions) != b or proprio.shape[0] != b:
        raise ValueError(f"a batch of {b} images needs {b} prompts, proprio rows and TTF states; got {len(prompts)}, "
                         f"{proprio.shape[0]} and {len(fusions)}")
    layers = {f.config.attention_layer for f in fusions if f is not None and f.needs_attention}
    if len(layers) > 1:
        raise ValueError(f"streams batched together must read one attention layer, got layers {sorted(layers)}")
    names = camera_names(model.config.num_images)
    features = camera_tokens(model, pixel_values)
    steps: list[dict[str, FusionStep] | None] = [None] * b
    rows = {c: {t: list(x.split(1)) for t, x in towers.items()} for c, towers in features.items()}
    for i, fusion in enumerate(fusions):
        if fusion is not None:
            own_rgb = None if rgb is None else rgb[i : i + 1]
            own = {c: {t: rows[c][t][i] for t in towers} for c, towers in rows.items()}
            fused, steps[i] = fusion.fuse(own, fusion_pixels(model, fusion.config, pixel_values[i : i + 1], own_rgb))
            for c in names:
                for t in fused[c]:
                    rows[c][t][i] = fused[c][t]
    patches = model.vision_embeddings([{t: torch.cat(x) for t, x in rows[c].items()} for c in names])
    actions = [None] * b
    lengths = [len(p) for p in prompts]
    for length in sorted(set(lengths)):
        group = [i for i in range(b) if lengths[i] == length]
        ids = torch.stack([torch.as_tensor(prompts[i], device=pixel_values.device) for i in group])
        embeds = model.embed_sequence(ids, patches[group], proprio[group])
        watching = [i for i in group if fusions[i] is not None and fusions[i].needs_attention]
        capture = attention_capture(model, next(iter(layers))) if watching else None
        out = model.decode_actions(embeds, length, capture)
        for row, i in enumerate(group):
            actions[i] = out[row : row + 1]
            if i in watching:
                c = fusions[i].config
                fusions[i].observe_attention(relevance(model, capture.probs[row : row + 1], length, c.attention_source,
                                                       c.max_text_rows))
    return [OFTStepOutput(actions[i], steps[i]) for i in range(b)]
