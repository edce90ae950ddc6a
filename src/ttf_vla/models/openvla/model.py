"""OpenVLA in plain PyTorch: vision towers -> (TTF) -> projector -> Llama -> 7 greedy action tokens.

The model holds no episode state: TTF state (`TemporalFusion`) and reuse state (`ReuseState`: the
decoder cache and what VLA-Cache / ttf-kqv keep between steps) are passed in per call, so one set of
weights serves a baseline and any number of TTF streams side by side. Where TTF touches the model is
`adapter.py` (`models.adapter`'s contract); the plain step is `OpenVLA.step_batch` (a batch of one is a batch);
the reuse settings' step is `reuse.py`; the policy picks one of the two.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn

from ...measure import flops
from ...fusion import TemporalFusion
from ..adapter import check_streams, fuse_streams, observe_streams
from .actions import ACTION_DIM
from .adapter import OpenVLAAdapter, OpenVLAInputs
from .config import OpenVLAConfig
from .llama import LlamaForCausalLM, generate_greedy
from .records import VISION_START, StepOutput
from .vision import FusedVisionBackbone, Projector

if TYPE_CHECKING:
    from ...settings import InferenceSetting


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


def check_plain_fusion(fusion: TemporalFusion) -> None:
    """A clear error when a TTF state's masks follow a reuse setting's step (it says so: `reuse_setting`), which
    the plain TTF step does not run: that setting's decoder reuse and the cues its masks read are in `reuse_step`."""
    setting = fusion.reuse_setting
    if setting is None:
        return
    raise ValueError(f"this TTF state's masks come from {fusion.source.label} ({setting}); it runs within that "
                     f"setting, one stream at a time: step it with models.openvla.reuse.reuse_step")


class OpenVLA(nn.Module):
    def __init__(self, config: OpenVLAConfig):
        super().__init__()
        self.config = config
        self.vision_backbone = FusedVisionBackbone(config)
        vision_dim = sum(self.vision_backbone.embed_dims.values())
        self.projector = Projector(vision_dim, config.text.hidden_size)
        self.language_model = LlamaForCausalLM(config.text)
        self.ttf = OpenVLAAdapter(self)
        # FLOP counting for the modules we do not write ourselves (the decoder counts its own matmuls).
        flops.install_hooks(self.vision_backbone)
        flops.install_hooks(self.projector)

    @property
    def num_patches(self) -> int:
        return self.config.num_patches

    @property
    def max_prompt_tokens(self) -> int:
        """The longest prompt (ids with BOS) whose sequence, patches and action tokens fit the decoder's positions."""
        return self.config.text.max_position_embeddings - self.num_patches - ACTION_DIM

    def check_fusion(self, fusion: TemporalFusion) -> None:
        """Fail early when a TTF config cannot apply to this architecture."""
        check_ttf_fits(self.config, fusion.config)

    def check_setting(self, setting: "InferenceSetting") -> None:
        """Fail early when a setting's TTF or VLA-Cache layers or patch grid do not fit this architecture."""
        check_setting_fits(self.config, setting)

    @torch.inference_mode()
    def step(self, pixel_values: torch.Tensor, input_ids: torch.Tensor, fusion: TemporalFusion | None = None,
             rgb: torch.Tensor | None = None) -> StepOutput:
        """One query of one stream: `step_batch` with a batch of one (several rows: streams without TTF)."""
        outs = self.step_batch(pixel_values, input_ids, None, [fusion] * pixel_values.shape[0], rgb)
        if len(outs) == 1:
            return outs[0]
        return StepOutput(torch.cat([o.token_ids for o in outs]), torch.cat([o.first_logits for o in outs]), None)

    @torch.inference_mode()
    def step_batch(self, pixel_values: torch.Tensor, input_ids: torch.Tensor, lengths: torch.Tensor | None,
                   fusions: list[TemporalFusion | None], rgb: torch.Tensor | None = None) -> list[StepOutput]:
        """One query of each of B episode streams (plain TTF or none per stream), one StepOutput each: towers,
        each stream's fusion, projector, decoder, each stream's next relevance. input_ids [B, L] with BOS first
        (tokenizer.prompt_ids), right-padded when `lengths` [B] gives the prompts' own lengths
        (adapter.pad_prompts): the padding sits after each row's prompt, so its real rows never attend to it
        (causal), and its action tokens overwrite it. The reuse settings keep one decoder cache per stream
        and step through `models.openvla.reuse.reuse_step`."""
        pixel_values = self._check_inputs(pixel_values, input_ids)
        b = pixel_values.shape[0]
        if lengths is not None and tuple(lengths.shape) != (b,):
            raise ValueError(f"a batch of {b} prompts needs {b} lengths, got {tuple(lengths.shape)}")
        layer = check_streams(fusions, b)
        for fusion in fusions:
            if fusion is not None:
                check_plain_fusion(fusion)
                self.check_fusion(fusion)
        inputs = OpenVLAInputs(pixel_values, input_ids, lengths, rgb)
        features, records = fuse_streams(self.ttf, inputs, self.ttf.vision_tokens(inputs), fusions)
        embeds, _ = self.ttf.decoder_rows(features, inputs, None)
        capture = self.ttf.attention_capture(layer, inputs) if layer is not None else None
        sequence_lengths = None if lengths is None else lengths.to(embeds.device) + VISION_START + self.num_patches - 1
        token_ids, first_logits = generate_greedy(self.language_model, embeds, ACTION_DIM, capture=capture,
                                                  lengths=sequence_lengths)
        observe_streams(self.ttf, inputs, capture, fusions)
        return [StepOutput(token_ids[i : i + 1], first_logits[i : i + 1], records[i]) for i in range(b)]

    def _check_inputs(self, pixel_values: torch.Tensor, input_ids: torch.Tensor) -> torch.Tensor:
        if input_ids.dim() != 2 or input_ids.shape[1] < 2:
            raise ValueError(f"input_ids must be [B, L>=2] with BOS first, got {tuple(input_ids.shape)}")
        if pixel_values.shape[0] != input_ids.shape[0]:
            raise ValueError(f"batch sizes differ: pixel_values {pixel_values.shape[0]}, input_ids {input_ids.shape[0]}")
        return pixel_values.to(self.dtype)

    def embed_sequence(self, input_ids: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        """[BOS] + projected patches + the prompt tokens after BOS: [B, 1 + N + L - 1, D]."""
        embed = self.language_model.embed
        return torch.cat([embed(input_ids[:, :1]), patches, embed(input_ids[:, 1:])], dim=1)

    @property
    def dtype(self) -> torch.dtype:
        return self.projector.fc1.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.projector.fc1.weight.device
