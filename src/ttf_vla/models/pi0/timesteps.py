"""The flow's time embedding, which pi0's action-time MLP and pi0.5's adaptive norms both read (a leaf module)."""

from __future__ import annotations

import math

import torch


def time_embedding(time: torch.Tensor, dim: int, min_period: float, max_period: float) -> torch.Tensor:
    """openpi's sine-cosine embedding of t [B] -> [B, dim], computed in float64, returned in t's dtype."""
    if dim % 2:
        raise ValueError(f"the time embedding needs an even width, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=time.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = (2 * math.pi / period)[None, :] * time[:, None].double()
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=1).to(time.dtype)
