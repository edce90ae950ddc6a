"""The refusal both of the server's protocols raise (HTTP `/act` and openpi's websocket), and the image and proprio
checks they share."""

from __future__ import annotations

import numpy as np


class RequestError(Exception):
    """A request the server refuses; over HTTP {"error": message, **extra} with this status, over the websocket
    a text frame with the message."""

    def __init__(self, status: int, message: str, **extra):
        super().__init__(message)
        self.status, self.message, self.extra = status, message, extra


def image_field(payload: dict, key: str, hint: str, kind: str) -> np.ndarray:
    """payload[key] as an HxWx3 uint8 image, or a refusal that says what came (`kind`: what the wire gave instead,
    e.g. "a JSON string") and what to send (`hint`)."""
    image = payload.get(key)
    if image is None:
        raise RequestError(400, f'"{key}" is missing: send {hint}')
    if not isinstance(image, np.ndarray):
        raise RequestError(400, f'"{key}" is not an image array (got {kind}): send {hint}')
    if image.dtype != np.uint8:
        raise RequestError(400, f'"{key}" must have dtype uint8 (0-255), got {image.dtype}')
    if image.ndim != 3 or image.shape[2] != 3 or 0 in image.shape:
        raise RequestError(400, f'"{key}" must have shape [H, W, 3] (RGB), got {list(image.shape)}')
    return image


def proprio_field(payload: dict, key: str, size: int, family: str, hint: str, kind: str) -> np.ndarray:
    """payload[key] as `size` finite float64 values, or a refusal naming what came (`kind`) and what to send."""
    value = payload.get(key)
    if value is None:
        raise RequestError(400, f'"{key}" is missing: this {family} checkpoint reads a {size}-d proprio; send {hint}')
    if isinstance(value, np.ndarray) and value.dtype.kind not in "iuf":
        raise RequestError(400, f'"{key}" must be {hint}, got dtype {value.dtype}')
    try:
        proprio = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RequestError(400, f'"{key}" must be {hint}, got {kind}') from None
    if proprio.shape != (size,) or not np.all(np.isfinite(proprio)):
        raise RequestError(400, f'"{key}" must be {hint} (finite), got shape {list(proprio.shape)}')
    return proprio
