"""The TTF algorithm as pure tensor functions: batch-first, no model knowledge, no state.

Masks are boolean ``[B, N]`` with True = recompute (use the current frame's token) and patch index
``row * grid + col`` (row-major over the patch grid).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

LUMA = (0.299, 0.587, 0.114)


def grayscale(images: torch.Tensor) -> torch.Tensor:
    """[B, 3, H, W] -> [B, H, W] luminance, computed in float32."""
    _check_images(images, "images")
    x = images.float()
    return LUMA[0] * x[:, 0] + LUMA[1] * x[:, 1] + LUMA[2] * x[:, 2]


def patch_pixel_difference(current: torch.Tensor, previous: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Mean |gray_t - gray_t-1| over each patch: [B, 3, H, W] x 2 -> [B, N] (row-major)."""
    if current.shape != previous.shape:
        raise ValueError(f"current frame {tuple(current.shape)} and previous frame {tuple(previous.shape)} differ in shape")
    height, width = current.shape[-2:]
    if height % patch_size or width % patch_size:
        raise ValueError(f"image {height}x{width} is not a whole number of {patch_size}-pixel patches")
    diff = (grayscale(current) - grayscale(previous)).abs()
    return F.avg_pool2d(diff.unsqueeze(1), patch_size, stride=patch_size).flatten(1)


def pixel_change_mask(
    current: torch.Tensor, previous: torch.Tensor, tau: float, patch_size: int, floor: str = "none"
) -> torch.Tensor:
    """Patches whose mean grayscale change is strictly greater than the threshold: [B, N] bool.

    floor="none": the threshold is tau (the paper). floor="median": tau plus each frame's median patch
    change, a noise floor. Sensor noise raises every patch's change alike, so the median follows it while
    a moving arm or object, which covers a minority of the patches, still stands out above it.
    """
    difference = patch_pixel_difference(current, previous, patch_size)
    if floor == "median":
        return difference > tau + difference.median(dim=1, keepdim=True).values
    if floor != "none":
        raise ValueError(f"unknown pixel floor {floor!r}; accepted: none, median")
    return difference > tau


def relevance_scores(attention: torch.Tensor, vision_start: int, num_patches: int, rows: slice | int) -> torch.Tensor:
    """Vision-patch relevance from one layer's attention probabilities.

    attention: [B, heads, Q, K] probabilities (rows = query positions, columns = key positions).
    vision_start: key index of the first vision patch; columns vision_start .. vision_start + N - 1 are read.
    rows: which query rows to average (a slice for text-to-vision, an int for one row such as the query
        that emits the first action token).
    Returns [B, N] float32: head mean, then row mean.
    """
    if attention.dim() != 4:
        raise ValueError(f"attention must be [B, heads, queries, keys], got shape {tuple(attention.shape)}")
    if vision_start + num_patches > attention.shape[-1]:
        raise ValueError(
            f"attention has {attention.shape[-1]} key columns; vision patches {vision_start}..{vision_start + num_patches - 1} do not fit"
        )
    selected = attention[:, :, rows, vision_start : vision_start + num_patches].float()
    if isinstance(rows, int):
        selected = selected.unsqueeze(2)
    if selected.shape[2] == 0:
        raise ValueError(f"no attention rows selected by {rows!r} out of {attention.shape[2]}")
    return selected.mean(dim=1).mean(dim=1)


def topk_mask(scores: torch.Tensor, k: int) -> torch.Tensor:
    """The k highest-scoring patches: [B, N] -> [B, N] bool; ties go to the lower patch index."""
    if scores.dim() != 2:
        raise ValueError(f"scores must be [B, N], got shape {tuple(scores.shape)}")
    if not 0 <= k <= scores.shape[1]:
        raise ValueError(f"k={k} must lie in [0, N={scores.shape[1]}]")
    # A stable descending sort keeps equal scores in index order.
    order = torch.sort(scores, dim=1, descending=True, stable=True).indices[:, :k]
    mask = torch.zeros_like(scores, dtype=torch.bool)
    return mask.scatter_(1, order, True)


def joint_topk_masks(scores: list[torch.Tensor], k: int) -> list[torch.Tensor]:
    """The k highest-scoring patches over several grids together ([B, N_i] each, e.g. one per camera), split
    back per grid; ties go to the earlier grid, then the lower index (as `topk_mask` over their concatenation)."""
    joint = topk_mask(torch.cat(scores, dim=1), k)
    return list(joint.split([s.shape[1] for s in scores], dim=1))


def combine_masks(mode: str, pixel_changed: torch.Tensor | None, attention_topk: torch.Tensor | None) -> torch.Tensor:
    """Recompute mask of a non-keyframe step: hybrid = pixel OR attention; or one of them alone."""
    if mode == "hybrid":
        return pixel_changed | attention_topk
    if mode == "pixel":
        return pixel_changed
    if mode == "attention":
        return attention_topk
    raise ValueError(f"unknown TTF mode {mode!r}")


def fuse_tokens(current: torch.Tensor, previous: torch.Tensor, recompute: torch.Tensor) -> torch.Tensor:
    """Hard fusion: current token where recompute, else the previous one. [B, N, D] x 2, [B, N] -> [B, N, D]."""
    if current.shape != previous.shape:
        raise ValueError(f"current tokens {tuple(current.shape)} and previous tokens {tuple(previous.shape)} differ in shape")
    if recompute.shape != current.shape[:2]:
        raise ValueError(f"mask {tuple(recompute.shape)} does not match tokens {tuple(current.shape)}")
    return torch.where(recompute.unsqueeze(-1), current, previous)


def is_keyframe(step: int, interval: int, has_cache: bool, rolling: bool = False) -> bool:
    """Step 0, whenever nothing is cached yet, and (unless the refresh is rolling) every `interval`-th step."""
    return step == 0 or not has_cache or (not rolling and step % interval == 0)


def rolling_refresh_mask(step: int, interval: int, batch: int, num_patches: int, device=None) -> torch.Tensor:
    """The patches a rolling refresh recomputes at `step`: index % interval == step % interval, [B, N] bool.

    Any `interval` consecutive steps refresh every patch once, so none is reused more than interval - 1
    steps in a row (the keyframe's bound). Row-major indices make the refreshed set a spread of diagonal
    stripes over the grid rather than a block, so no region goes stale as a whole.
    """
    index = torch.arange(num_patches, device=device)
    return (index % interval == step % interval).unsqueeze(0).expand(batch, num_patches).clone()


def _check_images(images: torch.Tensor, name: str) -> None:
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"{name} must be [B, 3, H, W], got shape {tuple(images.shape)}")
