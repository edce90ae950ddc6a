"""Image processing exactly as OpenVLA's `resize-naive` processor: PIL bicubic, ToTensor, per-tower normalise."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

# DINO's ImageNet statistics and SigLIP's 0.5, as stored (bf16-rounded) in the real preprocessor_config.json.
DEFAULT_MEANS = ((0.484375, 0.455078125, 0.40625), (0.5, 0.5, 0.5))
DEFAULT_STDS = ((0.228515625, 0.2236328125, 0.224609375), (0.5, 0.5, 0.5))


@dataclass
class ProcessedImage:
    pixel_values: torch.Tensor  # [B, 6, S, S]: DINO-normalised channels 0-2, SigLIP-normalised 3-5
    rgb: torch.Tensor  # [B, 3, S, S] in [0, 1], the image before normalisation


class ImageProcessor:
    def __init__(self, size: int = 224, means=DEFAULT_MEANS, stds=DEFAULT_STDS):
        if len(means) != 2 or len(stds) != 2 or any(len(v) != 3 for v in (*means, *stds)):
            raise ValueError("expected one 3-channel mean and std per tower (DINO, SigLIP)")
        self.size = size
        self.means = tuple(tuple(float(c) for c in m) for m in means)
        self.stds = tuple(tuple(float(c) for c in s) for s in stds)
        self._mean = torch.tensor(self.means).reshape(6, 1, 1)
        self._std = torch.tensor(self.stds).reshape(6, 1, 1)

    @classmethod
    def from_dir(cls, path: str | Path) -> "ImageProcessor":
        file = Path(path) / "preprocessor_config.json"
        if not file.is_file():
            raise FileNotFoundError(f"{file} is missing: the checkpoint needs its preprocessor_config.json")
        d = json.loads(file.read_text())
        means, stds = d.get("means"), d.get("stds")
        if means is None or stds is None:  # older files only keep the torchvision parameters
            params = d.get("tvf_normalize_params")
            if not params:
                raise ValueError(f"{file} has neither means/stds nor tvf_normalize_params")
            means, stds = [p["mean"] for p in params], [p["std"] for p in params]
        sizes = d.get("input_sizes") or [[3, 224, 224]]
        return cls(size=int(sizes[0][-1]), means=means, stds=stds)

    def to_dict(self) -> dict:
        return {
            "image_processor_type": "PrismaticImageProcessor",
            "processor_class": "PrismaticProcessor",
            "use_fused_vision_backbone": True,
            "image_resize_strategy": "resize-naive",
            "input_sizes": [[3, self.size, self.size]] * 2,
            "interpolations": ["bicubic", "bicubic"],
            "means": [list(m) for m in self.means],
            "stds": [list(s) for s in self.stds],
            "tvf_normalize_params": [{"mean": list(m), "std": list(s), "inplace": False} for m, s in zip(self.means, self.stds)],
            "tvf_resize_params": [{"size": [self.size, self.size], "interpolation": 3, "max_size": None, "antialias": True}] * 2,
            "tvf_do_letterbox": False,
        }

    def save(self, path: str | Path) -> None:
        (Path(path) / "preprocessor_config.json").write_text(json.dumps(self.to_dict(), indent=2))

    def __call__(self, image: Image.Image | np.ndarray) -> ProcessedImage:
        pil = to_pil(image)
        if pil.size != (self.size, self.size):
            pil = pil.resize((self.size, self.size), Image.Resampling.BICUBIC)
        rgb = torch.from_numpy(np.asarray(pil, dtype=np.float32) / 255.0).permute(2, 0, 1).unsqueeze(0)
        return ProcessedImage(self.normalize(rgb), rgb)

    def normalize(self, rgb: torch.Tensor) -> torch.Tensor:
        """[B, 3, S, S] in [0, 1] -> [B, 6, S, S]: DINO-normalised channels 0-2, SigLIP-normalised 3-5."""
        return (rgb.repeat(1, 2, 1, 1) - self._mean.to(rgb)) / self._std.to(rgb)


def to_pil(image: Image.Image | np.ndarray) -> Image.Image:
    """Accept a PIL image or an HxWx3 uint8 array; anything else is a clear error."""
    if isinstance(image, Image.Image):
        return image.convert("RGB")
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise ValueError(f"image array must be uint8 (0-255), got dtype {image.dtype}")
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
            raise ValueError(f"image array must be HxWx3 (RGB), got shape {image.shape}")
        return Image.fromarray(np.ascontiguousarray(image), mode="RGB")
    raise TypeError(f"image must be a PIL.Image or an HxWx3 uint8 numpy array, got {type(image).__name__}")
