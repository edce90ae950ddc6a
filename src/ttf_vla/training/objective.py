"""Behaviour cloning of OpenVLA's action tokens: teacher-forced next-token loss on the 7 action tokens.

The sequence is the one `OpenVLA.step` builds at inference, `[BOS] + patches + prompt tokens after BOS`,
followed by the first six action tokens, so the rows that predict action token k are exactly the rows
greedy decoding reads. Prompts of different lengths are right-padded: with causal attention, padding
after a sample's last token cannot change its earlier rows.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..models.openvla.actions import ACTION_DIM
from ..models.openvla.model import OpenVLA
from ..models.openvla.vision import TOWERS


def batch_sequences(prompts: list[list[int]], action_tokens: torch.Tensor, pad_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Token rows `prompt + action_tokens[:6]`, right-padded with `pad_id`: ([B, L], prompt lengths [B])."""
    if action_tokens.shape != (len(prompts), ACTION_DIM):
        raise ValueError(f"action_tokens must be [B, {ACTION_DIM}] for {len(prompts)} prompts, got {tuple(action_tokens.shape)}")
    lengths = torch.tensor([len(p) for p in prompts])
    width = int(lengths.max()) + ACTION_DIM - 1
    rows = torch.full((len(prompts), width), pad_id, dtype=torch.long)
    for i, prompt in enumerate(prompts):
        rows[i, : len(prompt)] = torch.tensor(prompt)
        rows[i, len(prompt) : len(prompt) + ACTION_DIM - 1] = action_tokens[i, :-1]
    return rows, lengths


def action_logits(model: OpenVLA, pixel_values: torch.Tensor, rows: torch.Tensor, prompt_lengths: torch.Tensor) -> torch.Tensor:
    """Logits [B, 7, V] of the rows that predict the 7 action tokens (the inference code path, with grad)."""
    return action_logits_of_patches(model, patch_tokens(model, pixel_values), rows, prompt_lengths)


def patch_tokens(model: OpenVLA, pixel_values: torch.Tensor) -> torch.Tensor:
    """The projected patch tokens [B, N, D] that the decoder reads: both towers' features, through the projector."""
    features = model.vision_backbone(pixel_values)
    return model.projector(torch.cat([features[t] for t in TOWERS], dim=-1))


def action_logits_of_patches(model: OpenVLA, patches: torch.Tensor, rows: torch.Tensor, prompt_lengths: torch.Tensor) -> torch.Tensor:
    """`action_logits` from the patch tokens on."""
    embeds = model.embed_sequence(rows, patches)
    positions = torch.arange(embeds.shape[1], device=embeds.device)
    hidden = model.language_model(embeds, positions, logits_for=None)
    # The last prompt token sits at position N + L - 1 (BOS at 0, patches at 1..N, prompt[1:] after).
    first = model.num_patches + prompt_lengths.to(embeds.device) - 1
    index = first[:, None] + torch.arange(ACTION_DIM, device=embeds.device)
    picked = hidden.gather(1, index[..., None].expand(-1, -1, hidden.shape[-1]))
    return model.language_model.logits(picked)


def soft_token_loss(logits: torch.Tensor, targets: torch.Tensor, sigma_bins: float, lowest_id: int, highest_id: int) -> torch.Tensor:
    """Cross-entropy against a Gaussian over neighbouring action bins (sigma 0: plain one-hot).

    Bins are ordered values, so a neighbour of the right bin is a nearly right action; spreading the
    target over neighbours teaches that order. Greedy decoding still reads the argmax token.
    """
    logp = F.log_softmax(logits.float(), dim=-1)
    if sigma_bins <= 0:
        return -logp.gather(-1, targets[..., None]).mean()
    reach = max(1, math.ceil(3 * sigma_bins))
    offsets = torch.arange(-reach, reach + 1, device=targets.device)
    ids = targets[..., None] + offsets
    weights = torch.exp(-0.5 * (offsets.float() / sigma_bins) ** 2).expand(ids.shape).clone()
    valid = (ids >= lowest_id) & (ids <= highest_id)
    weights = torch.where(valid, weights, torch.zeros_like(weights))
    weights = weights / weights.sum(-1, keepdim=True)
    picked = logp.gather(-1, ids.clamp(lowest_id, highest_id))
    return -(weights * picked).sum(-1).mean()


def crops(rgb: torch.Tensor, crop_scale: float, generator: torch.Generator | None = None, centre: bool = False) -> torch.Tensor:
    """Square crops of `crop_scale` of the area, resized back (bilinear) to the input size.

    Random positions for training; `centre=True` gives evaluation's view (the LIBERO protocol of the
    fine-tuned checkpoints takes the centre crop of this area). rgb: [B, 3, H, W] in [0, 1].
    """
    if not 0 < crop_scale <= 1:
        raise ValueError(f"crop_scale must be in (0, 1], got {crop_scale}")
    side = math.sqrt(crop_scale)
    b = rgb.shape[0]
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = side
    if not centre:
        theta[:, :, 2] = (torch.rand(b, 2, generator=generator) * 2 - 1) * (1 - side)
    grid = F.affine_grid(theta.to(rgb), list(rgb.shape), align_corners=False)
    return F.grid_sample(rgb, grid, mode="bilinear", padding_mode="border", align_corners=False)
