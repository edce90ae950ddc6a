"""OFT's inputs as the model takes them (a leaf: imports only torch): the cameras' channels and their names."""

from __future__ import annotations

import torch

CHANNELS_PER_IMAGE = 6  # DINOv2's and SigLIP's normalised copies of one camera image


def camera_names(num_images: int) -> tuple[str, ...]:
    """OFT's image order: the third-person camera first, then the wrist camera(s)."""
    if num_images == 1:
        return ("primary",)
    if num_images == 2:
        return ("primary", "wrist")
    return ("primary", *(f"wrist_{i}" for i in range(1, num_images)))


def split_images(pixel_values: torch.Tensor, num_images: int) -> torch.Tensor:
    """[B, 6 * num_images, H, W] -> [num_images, B, 6, H, W] (camera 0 is the third-person view)."""
    channels = CHANNELS_PER_IMAGE * num_images
    if pixel_values.dim() != 4 or pixel_values.shape[1] != channels:
        raise ValueError(f"pixel_values must be [B, {channels}, H, W] ({num_images} cameras x DINO + SigLIP channels), "
                         f"got {tuple(pixel_values.shape)}")
    b, _, h, w = pixel_values.shape
    return pixel_values.reshape(b, num_images, CHANNELS_PER_IMAGE, h, w).transpose(0, 1)
