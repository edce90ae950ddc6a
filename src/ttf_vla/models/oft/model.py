"""OpenVLA-OFT in plain PyTorch: OpenVLA's towers, projector and Llama, read bidirectionally, plus the L1
regression head and the proprio projector. One forward gives a chunk of normalised actions.

The sequence (SPEC section 13):

    [BOS] [camera 0 patches] [camera 1 patches] [proprio] [prompt after BOS, ending with 29871]
    [chunk * action_dim placeholders, embeddings exactly zero] [</s>]

Every row attends to every row (the reference's transformers fork turns SDPA's causal flag off). The head
reads the final normed hidden states from the prompt's last position on, one row before each action's
own placeholder (the reference's slice, as it was trained), timestep-major.
"""

from __future__ import annotations

import torch
from torch import nn

from ...measure import flops
from ...fusion import CameraFusion
from ..adapter import check_streams, fuse_streams, observe_streams
from ..openvla.llama import AttentionCapture, KVCache
from ..openvla.model import OpenVLA, check_ttf_fits
from ..openvla.records import VISION_START
from ..openvla.tokenizer import EOS_ID
from ..openvla.vision import TOWERS
from .adapter import OFTAdapter, OFTInputs, OFTStepOutput
from .config import OFTConfig
from .heads import L1RegressionActionHead, ProprioProjector
from .kv_reuse import KVReuse, reuse_step
from .layout import camera_names, split_images


class OpenVLAOFT(nn.Module):
    def __init__(self, config: OFTConfig):
        super().__init__()
        self.config = config
        self.vla = OpenVLA(config.vla)
        hidden = config.vla.text.hidden_size
        self.action_head = L1RegressionActionHead(hidden, config.action_dim, config.head_blocks)
        self.proprio_projector = ProprioProjector(hidden, config.proprio_dim)
        flops.install_hooks(self.action_head)
        flops.install_hooks(self.proprio_projector)
        self.ttf = OFTAdapter(self)

    def image_features(self, pixel_values: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        """Each camera's {tower: [B, N, D]} patch features; the cameras run through the towers as one batch."""
        images = split_images(pixel_values, self.config.num_images)
        n, b = images.shape[:2]
        with flops.phase("vision"):
            features = self.vla.vision_backbone(images.reshape(n * b, *images.shape[2:]))
        return [{t: features[t][i * b : (i + 1) * b] for t in TOWERS} for i in range(n)]

    def vision_embeddings(self, features: list[dict[str, torch.Tensor]]) -> torch.Tensor:
        """The cameras' projected patches, camera after camera: [B, num_images * N, D]."""
        with flops.phase("projector"):
            return torch.cat([self.vla.projector(torch.cat([f[t] for t in TOWERS], dim=-1)) for f in features], dim=1)

    def embed_sequence(self, input_ids: torch.Tensor, patches: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """The whole OFT sequence [B, 1 + patches + 1 + (L - 1) + chunk * action_dim + 1, D]."""
        embed = self.vla.language_model.embed
        b = input_ids.shape[0]
        with flops.phase("projector"):
            proprio_token = self.proprio_projector(proprio)[:, None]
        placeholders = patches.new_zeros(b, self.config.num_action_positions, patches.shape[-1])
        stop = embed(torch.full((b, 1), EOS_ID, dtype=torch.long, device=input_ids.device))
        return torch.cat([embed(input_ids[:, :1]), patches, proprio_token, embed(input_ids[:, 1:]), placeholders, stop], dim=1)

    @property
    def max_prompt_tokens(self) -> int:
        """The longest prompt (ids with BOS) whose sequence fits the decoder's positions: around it BOS, every
        camera's patches, the proprio token, the placeholders and </s>."""
        c = self.config
        return c.vla.text.max_position_embeddings - c.num_vision_tokens - c.num_action_positions - 2

    def sequence_length(self, prompt_length: int) -> int:
        """Rows of the whole sequence for a prompt of `prompt_length` ids (BOS included)."""
        return VISION_START + self.config.num_vision_tokens + 1 + prompt_length - 1 + self.config.num_action_positions + 1

    def action_rows(self, prompt_length: int) -> slice:
        """The rows the head reads: from the prompt's last token (29871) to the second-to-last placeholder."""
        start = VISION_START + self.config.num_vision_tokens + 1 + prompt_length - 2
        return slice(start, start + self.config.num_action_positions)

    @torch.inference_mode()
    def predict(self, pixel_values: torch.Tensor, input_ids: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Normalised actions [B, chunk, action_dim] from pixel_values [B, 6 * num_images, H, W] (the
        processor's output per camera, concatenated), the prompt ids [B, L] (BOS first, ending with 29871,
        as `PromptTokenizer.prompt_ids`), and normalised proprio [B, proprio_dim]."""
        return self.step(pixel_values, input_ids, proprio).actions

    @torch.inference_mode()
    def step(self, pixel_values: torch.Tensor, input_ids: torch.Tensor, proprio: torch.Tensor,
             fusion: CameraFusion | None = None, rgb: torch.Tensor | None = None, reuse: KVReuse | None = None
             ) -> OFTStepOutput:
        """`predict` with the episode's TTF state (`CameraFusion` over this model's cameras, or None); `rgb`
        [B, 3 * cameras, H, W] for a config that compares [0, 1] RGB images. One stream: `step_batch` with a
        batch of one, or with `reuse` (the episode's K/V reuse state, an approximation being measured) the
        K/V-reuse path, `kv_reuse.reuse_step`."""
        pixel_values, proprio = self._check_inputs(pixel_values, input_ids, proprio)
        if reuse is not None:
            if fusion is not None:
                self.check_fusion(fusion)
            return reuse_step(self, OFTInputs(pixel_values, list(input_ids), proprio, rgb), fusion, reuse)
        outs = self.step_batch(pixel_values, list(input_ids), proprio, [fusion] * input_ids.shape[0], rgb)
        if len(outs) == 1:
            return outs[0]
        return OFTStepOutput(torch.cat([o.actions for o in outs]), None)  # streams without TTF (one state each else)

    @torch.inference_mode()
    def step_batch(self, pixel_values: torch.Tensor, prompts: list[torch.Tensor], proprio: torch.Tensor,
                   fusions: list[CameraFusion | None], rgb: torch.Tensor | None = None) -> list[OFTStepOutput]:
        """One query of each of B episode streams, each with its own prompt ids [L_i] and TTF state (or None):
        the towers and the projector run batched, each stream's TTF state fuses its own row, the decoder runs
        once per prompt length (every row sees every row, so padding would be read), each stream reading its
        own attention rows. One OFTStepOutput each."""
        if len(prompts) != pixel_values.shape[0] or any(p.dim() != 1 or p.shape[0] < 2 for p in prompts):
            raise ValueError(f"prompts must be one [L>=2] id tensor per image ({pixel_values.shape[0]}), BOS first")
        b = pixel_values.shape[0]
        pixel_values, proprio = self._check_inputs(pixel_values, prompts[0][None].expand(b, -1), proprio)
        layer = check_streams(fusions, b)
        for fusion in fusions:
            if fusion is not None:
                self.check_fusion(fusion)
        inputs = OFTInputs(pixel_values, list(prompts), proprio, rgb)
        tokens, steps = fuse_streams(self.ttf, inputs, self.ttf.vision_tokens(inputs), fusions)
        actions = [None] * b
        lengths = [len(p) for p in prompts]
        for length in sorted(set(lengths)):
            group = [i for i in range(b) if lengths[i] == length]
            own = inputs.rows(group)
            embeds, _ = self.ttf.decoder_rows({c: {t: x[group] for t, x in towers.items()} for c, towers in tokens.items()},
                                              own, None)
            watching = [fusions[i] for i in group]
            capture = self.ttf.attention_capture(layer, own) if layer is not None and any(
                f is not None and f.needs_attention for f in watching) else None
            out = self.decode_actions(embeds, length, capture)
            observe_streams(self.ttf, own, capture, watching)
            for row, i in enumerate(group):
                actions[i] = out[row : row + 1]
        return [OFTStepOutput(actions[i], steps[i]) for i in range(b)]

    def check_fusion(self, fusion: CameraFusion) -> None:
        check_ttf_fits(self.config.vla, fusion.config)  # per camera: its 256 patches, the decoder's layers
        if tuple(fusion.cameras) != camera_names(self.config.num_images):
            raise ValueError(f"the TTF state has cameras {list(fusion.cameras)}, this model takes "
                             f"{list(camera_names(self.config.num_images))}")

    def decode_actions(self, embeds: torch.Tensor, prompt_length: int, capture: AttentionCapture | None = None,
                       cache: KVCache | None = None, positions: torch.Tensor | None = None) -> torch.Tensor:
        """The bidirectional decoder over the sequence's rows `embeds` (`capture`: one layer's probabilities
        beside it), then the action head. With `cache`, every row's K/V is written there; with `positions` too
        (the rows' sorted positions, from the action rows to the end among them: `OFTAdapter.decoder_rows`),
        only those rows run and the others' K/V are the cache's, from an earlier query: K/V reuse, an
        approximation under bidirectional attention."""
        action_rows = self.action_rows(prompt_length)
        if positions is None:
            positions, index = torch.arange(embeds.shape[1], device=embeds.device), action_rows
        else:
            if cache is None:
                raise ValueError("positions= reads the other rows' K/V from a cache: pass cache=")
            positions = positions.to(embeds.device)
            end = action_rows.stop + 2  # the last placeholder and </s>
            wanted = torch.arange(action_rows.start, end, device=embeds.device)
            if positions.shape[0] != embeds.shape[1] or not bool(torch.isin(wanted, positions).all()):
                raise ValueError("positions= must give each row's position and include every row from the action "
                                 "rows to the sequence's end")
            start = int(torch.searchsorted(positions, torch.tensor(action_rows.start, device=embeds.device)))
            index = slice(start, start + self.config.num_action_positions)
        with flops.phase("prefill"):
            hidden = self.vla.language_model(embeds, positions, cache=cache, capture=capture, logits_for=None, causal=False)
        with flops.phase("head"):
            return self.action_head(hidden[:, index])

    def _check_inputs(self, pixel_values: torch.Tensor, input_ids: torch.Tensor, proprio: torch.Tensor):
        if input_ids.dim() != 2 or input_ids.shape[1] < 2:
            raise ValueError(f"input_ids must be [B, L>=2] with BOS first, got {tuple(input_ids.shape)}")
        b = input_ids.shape[0]
        if proprio.shape != (b, self.config.proprio_dim):
            raise ValueError(f"proprio must be [B={b}, {self.config.proprio_dim}] (normalised: eef position, axis-angle, "
                             f"gripper qpos), got {tuple(proprio.shape)}")
        if pixel_values.shape[0] != b:
            raise ValueError(f"batch sizes differ: pixel_values {pixel_values.shape[0]}, input_ids {b}")
        return pixel_values.to(self.dtype), proprio.to(self.dtype)

    @property
    def dtype(self) -> torch.dtype:
        return self.vla.dtype

    @property
    def device(self) -> torch.device:
        return self.vla.device
