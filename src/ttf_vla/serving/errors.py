"""The refusal both of the server's protocols raise (HTTP `/act` and openpi's websocket), and the image check
they share."""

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
