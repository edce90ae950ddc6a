"""Photometric augmentation as OpenVLA's fine-tuning applies it (dlimp's `augment_image` under TensorFlow).

OpenVLA and OpenVLA-OFT train with, in this order: a random crop of 0.9 of the area (see
`objective.crops`), brightness (an added delta in [-0.2, 0.2]), contrast (each channel scaled about its
mean by a factor in [0.8, 1.2]), saturation (HSV saturation scaled by a factor in [0.8, 1.2]) and hue (an
added shift in [-0.05, 0.05] of the hue circle), clipping to [0, 1] after each step, with one draw per
image. It is also the ordinary defence against renderer and lighting drift (docs/simulator.md).

Pure tensor functions on [B, 3, H, W] float images in [0, 1]; each draws from the given generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Photometric:
    """Strengths of the jitter; all zero (`NONE`) leaves images untouched."""

    brightness: float = 0.2  # max added delta
    contrast: float = 0.2  # factor in [1 - c, 1 + c]
    saturation: float = 0.2  # factor in [1 - s, 1 + s]
    hue: float = 0.05  # max shift, in turns of the hue circle

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation"):
            value = getattr(self, name)
            if not 0 <= value < 1:
                raise ValueError(f"{name} jitter must be in [0, 1), got {value}")
        if not 0 <= self.hue <= 0.5:
            raise ValueError(f"hue jitter must be in [0, 0.5] (turns of the hue circle), got {self.hue}")

    @property
    def enabled(self) -> bool:
        return any((self.brightness, self.contrast, self.saturation, self.hue))


OPENVLA = Photometric()
NONE = Photometric(0.0, 0.0, 0.0, 0.0)


def _uniform(b: int, low: float, high: float, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    return (low + (high - low) * torch.rand(b, generator=generator)).to(like)[:, None, None, None]


def adjust_brightness(rgb: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    return (rgb + delta).clamp(0, 1)


def adjust_contrast(rgb: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    mean = rgb.mean(dim=(2, 3), keepdim=True)  # per image and channel, as TensorFlow's adjust_contrast
    return ((rgb - mean) * factor + mean).clamp(0, 1)


def adjust_saturation(rgb: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """HSV saturation times `factor`, hue and value kept. For fixed hue and value each channel is
    `v - (v - c)`, linear in the saturation, so scaling saturation scales each channel's distance to v."""
    value = rgb.amax(dim=1, keepdim=True)
    low = rgb.amin(dim=1, keepdim=True)
    saturation = torch.where(value > 0, (value - low) / value.clamp_min(1e-12), torch.zeros_like(value))
    scaled = (saturation * factor).clamp(0, 1)
    ratio = torch.where(saturation > 0, scaled / saturation.clamp_min(1e-12), torch.ones_like(saturation))
    return (value - (value - rgb) * ratio).clamp(0, 1)


def rgb_to_hsv(rgb: torch.Tensor) -> torch.Tensor:
    r, g, b = rgb.unbind(1)
    value, _ = rgb.max(dim=1)
    low, _ = rgb.min(dim=1)
    chroma = value - low
    safe = torch.where(chroma > 0, chroma, torch.ones_like(chroma))
    hue = torch.where(value == r, ((g - b) / safe) % 6, torch.where(value == g, (b - r) / safe + 2, (r - g) / safe + 4))
    hue = torch.where(chroma > 0, hue / 6, torch.zeros_like(hue))
    saturation = torch.where(value > 0, chroma / torch.where(value > 0, value, torch.ones_like(value)), torch.zeros_like(value))
    return torch.stack([hue, saturation, value], dim=1)


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    hue, saturation, value = hsv.unbind(1)
    k = (torch.tensor([5.0, 3.0, 1.0], device=hsv.device, dtype=hsv.dtype)[None, :, None, None] + 6 * hue[:, None]) % 6
    weight = torch.clamp(torch.minimum(k, 4 - k), 0, 1)
    return value[:, None] - value[:, None] * saturation[:, None] * weight


def adjust_hue(rgb: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    hsv = rgb_to_hsv(rgb)
    hue = (hsv[:, :1] + shift) % 1.0
    return hsv_to_rgb(torch.cat([hue, hsv[:, 1:]], dim=1)).clamp(0, 1)


def photometric(rgb: torch.Tensor, jitter: Photometric, generator: torch.Generator | None = None) -> torch.Tensor:
    """Brightness, contrast, saturation, hue (dlimp's order), one random draw of each per image."""
    if rgb.dim() != 4 or rgb.shape[1] != 3:
        raise ValueError(f"photometric augmentation takes [B, 3, H, W] images, got {tuple(rgb.shape)}")
    b = rgb.shape[0]
    out = rgb
    if jitter.brightness:
        out = adjust_brightness(out, _uniform(b, -jitter.brightness, jitter.brightness, generator, out))
    if jitter.contrast:
        out = adjust_contrast(out, _uniform(b, 1 - jitter.contrast, 1 + jitter.contrast, generator, out))
    if jitter.saturation:
        out = adjust_saturation(out, _uniform(b, 1 - jitter.saturation, 1 + jitter.saturation, generator, out))
    if jitter.hue:
        out = adjust_hue(out, _uniform(b, -jitter.hue, jitter.hue, generator, out))
    return out
