"""The refusal both of the server's protocols raise (HTTP `/act` and openpi's websocket)."""

from __future__ import annotations


class RequestError(Exception):
    """A request the server refuses; over HTTP {"error": message, **extra} with this status, over the websocket
    a text frame with the message."""

    def __init__(self, status: int, message: str, **extra):
        super().__init__(message)
        self.status, self.message, self.extra = status, message, extra
