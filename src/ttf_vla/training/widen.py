"""Start a wider model from a trained narrower one (Net2WiderNet, Chen et al. 2016).

Every vision channel is duplicated: the residual stream [h] becomes [h, h], each attention head gets a
twin, each MLP unit a twin, and a layer that reads a duplicated axis reads each copy at half weight. Layer
norms see the same mean and variance over [h, h] as over [h], so the wider towers compute exactly what the
narrow ones did, and so does the whole model. The twins then get the same gradients and would stay twins:
a little noise on the copies lets them part.
"""

from __future__ import annotations

import torch

# Rows stacked from several projections (q, k, v) duplicate within each part, so that head h's twin is
# head h + heads in the wider layer.
ROW_PARTS = {".attn.qkv.": 3, ".attn_pool.kv.": 2}
# The projector reads the two towers' features side by side: each tower's part duplicates in place.
PROJECTOR_INPUT = "projector.fc1.weight"
TOWER_WIDTHS = ("vision_backbone.featurizer.patch_embed.proj.weight", "vision_backbone.fused_featurizer.patch_embed.proj.weight")


def _part_sizes(length: int, parts: int | tuple[int, ...]) -> tuple[int, ...]:
    sizes = (length // parts,) * parts if isinstance(parts, int) else tuple(parts)
    if sum(sizes) != length or min(sizes) < 1:
        raise ValueError(f"an axis of {length} does not split into parts {sizes}")
    return sizes


def _duplicate(tensor: torch.Tensor, axis: int, sizes: tuple[int, ...]) -> torch.Tensor:
    return torch.cat([piece for part in tensor.split(sizes, dim=axis) for piece in (part, part)], dim=axis)


def _second_copies(length: int, axis: int, ndim: int, sizes: tuple[int, ...]) -> torch.Tensor:
    """True on the second copy of every part along `axis` (after `_duplicate`), broadcastable."""
    flags = torch.cat([torch.arange(2 * n) >= n for n in sizes])
    return flags.reshape([-1 if i == axis else 1 for i in range(ndim)])


def widen_tensor(name: str, narrow: torch.Tensor, wide_shape: torch.Size, noise: float = 0.0,
                 generator: torch.Generator | None = None, input_parts: tuple[int, ...] | None = None) -> torch.Tensor:
    """`narrow` laid out for `wide_shape`, where every axis is equal or exactly twice as long.

    A doubled axis 1 of a matrix is an input axis: each copy gets half the weight, so the output is unchanged;
    `input_parts` are the sizes of the features it reads side by side (default: one part). `noise` (relative
    to the tensor's std) goes on the second copies only.
    """
    if len(wide_shape) != narrow.dim():
        raise ValueError(f"{name}: {tuple(narrow.shape)} cannot widen to {tuple(wide_shape)} (another number of axes)")
    out, copies = narrow.float(), torch.zeros(narrow.shape, dtype=torch.bool)
    for axis, (old, new) in enumerate(zip(narrow.shape, wide_shape)):
        if new == old:
            continue
        if new != 2 * old:
            raise ValueError(f"{name}: axis {axis} goes from {old} to {new}; widening only doubles an axis")
        is_input = narrow.dim() == 2 and axis == 1
        parts = (input_parts or 1) if is_input else next((n for key, n in ROW_PARTS.items() if key in name), 1)
        try:
            sizes = _part_sizes(old, parts)
        except ValueError as e:
            raise ValueError(f"{name}: {e}") from None
        out = _duplicate(out, axis, sizes) / (2.0 if is_input else 1.0)
        copies = _duplicate(copies, axis, sizes) | _second_copies(new, axis, out.dim(), sizes)
    if noise and copies.any():
        scale = noise * float(narrow.float().std()) if narrow.numel() > 1 else noise
        out = out + torch.randn(out.shape, generator=generator) * scale * copies
    return out.to(narrow.dtype)


def widen_state_dict(narrow: dict[str, torch.Tensor], wide: dict[str, torch.Tensor], noise: float = 0.0,
                     generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """The narrow model's weights in the wide model's shapes; both must hold the same tensor names."""
    missing, extra = sorted(set(wide) - set(narrow)), sorted(set(narrow) - set(wide))
    if missing or extra:
        raise ValueError(f"the two models differ in more than width: {len(missing)} tensors missing, e.g. "
                         f"{(missing or ['-'])[0]}; {len(extra)} extra, e.g. {(extra or ['-'])[0]}")
    towers = tuple(int(narrow[key].shape[0]) for key in TOWER_WIDTHS if key in narrow)
    return {name: widen_tensor(name, narrow[name], wide[name].shape, noise, generator,
                               towers if name == PROJECTOR_INPUT else None) for name in wide}
