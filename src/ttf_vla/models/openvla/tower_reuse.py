"""ttf-kqv inside the vision towers: timm's ViT block loop with each block's K/V kept between steps.

On a keyframe every row is computed (bit-identical to timm) and each block's K/V are stored; on a later
step only the prefix tokens and the patches TTF recomputes enter the blocks, and the other patches' K/V
come from the last step that computed them. A copy of timm's `Block.forward`, so `check_tower` refuses
any block it does not match.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ...measure import flops


def check_tower(tower) -> None:
    """The towers' K/V reuse re-implements timm's ViT block; refuse anything else."""
    blocks = getattr(tower, "blocks", None)
    if blocks is None or len(blocks) < 2:
        raise ValueError("K/V reuse in a tower needs a timm VisionTransformer with at least 2 blocks")
    for block in blocks:
        attn = getattr(block, "attn", None)
        if type(block).__name__ != "Block" or type(attn).__name__ != "Attention" or getattr(attn, "gate", None) is not None:
            raise ValueError(f"K/V reuse in a tower supports timm's plain ViT Block/Attention, got {type(block).__name__}")
        if not attn.fused_attn:
            raise ValueError("K/V reuse in a tower needs timm's fused attention (TIMM_FUSED_ATTN must not disable it)")


def tower_features_with_reuse(tower, images: torch.Tensor, keep: torch.Tensor | None, kv: list) -> tuple[torch.Tensor, int]:
    """Second-to-last block features [B, N, D] (prefix tokens dropped), as `vision.tower_features`.

    keep None: every row is computed (bit-identical to timm) and each block's K/V are stored in `kv`.
    keep [N] bool: only the prefix tokens and the kept patches are computed; the other patches' K/V
    come from `kv` (the last step that computed them) and their output rows are zero (TTF replaces
    them by the previous fused token). The discarded last block is not run.
    """
    check_tower(tower)
    x = tower.norm_pre(tower.patch_drop(tower._pos_embed(tower.patch_embed(images))))
    prefix = tower.num_prefix_tokens
    rows = None
    if keep is not None:
        if len(kv) != len(tower.blocks) - 1:
            raise RuntimeError("ttf-kqv: the tower has no K/V from a previous step (no silent fallback)")
        rows = torch.cat([torch.arange(prefix, device=x.device), keep.nonzero().flatten().to(x.device) + prefix])
        x = x[:, rows]
    for i, block in enumerate(tower.blocks[:-1]):
        x = _block(block, x, rows, kv, i)
    if rows is None:
        return x[:, prefix:], x.shape[1]
    out = x.new_zeros(x.shape[0], keep.numel(), x.shape[-1])
    out[:, keep.to(x.device)] = x[:, prefix:]
    return out, x.shape[1]


def _block(block, x: torch.Tensor, rows: torch.Tensor | None, kv: list, index: int) -> torch.Tensor:
    """timm's Block.forward with the attention's K/V read from / written to the per-episode store."""
    attn = block.attn
    h = block.norm1(x)
    b, t, _ = h.shape
    qkv = attn.qkv(h).reshape(b, t, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4)
    q, k, v = qkv.unbind(0)
    q, k = attn.q_norm(q), attn.k_norm(k)
    if rows is None:
        kv.append((k.clone(), v.clone()))  # all rows: attend exactly as timm does
        keys, values = k, v
    else:
        keys, values = kv[index]
        keys[:, :, rows] = k
        values[:, :, rows] = v
    flops.add(flops.attention_flops(b, attn.num_heads, t, keys.shape[2], attn.head_dim))
    o = F.scaled_dot_product_attention(q, keys, values)
    o = attn.proj_drop(attn.proj(attn.norm(o.transpose(1, 2).reshape(b, t, attn.attn_dim))))
    x = x + block.drop_path1(block.ls1(o))
    return x + block.drop_path2(block.ls2(block.mlp(block.norm2(x))))
