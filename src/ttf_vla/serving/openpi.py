"""openpi's websocket protocol on the server's own port, so that openpi's robots talk to `ttf-vla serve` unchanged.

The wire, as `openpi_client.websocket_client_policy` (0.1.2) speaks it: the client connects to ws://host:port/
(path `/`, no compression), sending `Authorization: Api-Key KEY` when it has a key, and reads one message, the
server's metadata. Then it sends each observation as one binary msgpack-numpy message (`msgpack_numpy.py`) and
reads one answer, a map holding "actions" ([chunk, action_dim]). A text frame is an error, which the client
raises; openpi's server then closes the connection, and so does this one (docs/serving.md).

Each connection has its own session (`SessionRegistry.open_connection`): its own policy over the shared
weights, through the same batcher and per-session FIFO as HTTP requests, dropped when the connection closes.
`{"__ctrl__": "episode_start"}` (newer openpi clients) starts a new episode. Every message is checked
completely before its session is touched.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from fastapi import WebSocket
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from ..policies import Observation
from .errors import RequestError, image_field, proprio_field
from .msgpack_numpy import MsgpackNumpyError, packb, unpackb

log = logging.getLogger("ttf_vla.serving")

PROMPT, STATE, UNNORM_KEY, CTRL = "prompt", "observation/state", "unnorm_key", "__ctrl__"
IMAGE_HINT = "an HxWx3 uint8 RGB array (msgpack-numpy, as openpi_client packs a numpy array)"
ACKS = {"episode_start": "episode_start", "episode_end": "episode_end"}  # any other control is answered "ignored"
# RFC 6455 close codes: why the server closed after its text frame.
CLOSE_IDLE, CLOSE_UNSUPPORTED, CLOSE_REFUSED, CLOSE_TOO_BIG, CLOSE_FAILED = 1000, 1003, 1008, 1009, 1011
CLOSE_REASONS = {CLOSE_IDLE: "idle past the session timeout", CLOSE_UNSUPPORTED: "text frame: send binary msgpack-numpy",
                 CLOSE_REFUSED: "refused: see the text frame", CLOSE_TOO_BIG: "message too big: see the text frame",
                 CLOSE_FAILED: "policy failed: see the text frame"}


def image_key(camera: str, first: bool) -> str:
    """openpi's LIBERO names: the first camera is "observation/image", every other "observation/<camera>_image"
    ("observation/wrist_image"), whatever the family."""
    return "observation/image" if first else f"observation/{camera}_image"


@dataclass(frozen=True)
class Control:
    name: Any  # the "__ctrl__" value, as sent

    @property
    def ack(self) -> str:
        return ACKS.get(self.name, "ignored") if isinstance(self.name, str) else "ignored"


@dataclass(frozen=True)
class OpenpiInputs:
    """What an observation message must hold for the policy the server runs (read from what it declares)."""

    family: str  # its title, for messages
    cameras: tuple[str, ...]
    proprio_dim: int
    check_instruction: Callable[[Any, str], str]  # the HTTP route's checks (length, tokens)
    resolve_key: Callable[[Any, str], str]
    preprocess: Callable[[np.ndarray], np.ndarray]  # the family's server-side image preparation, as for HTTP
    keyed_stats: bool = True  # whether the checkpoint's statistics are per dataset (a message may name its key)

    @property
    def keys(self) -> dict[str, str]:
        """Message key -> what it is: each camera's image, the proprio, the prompt, the optional statistics key."""
        keys = {image_key(camera, i == 0): f"camera {camera}" for i, camera in enumerate(self.cameras)}
        if self.proprio_dim:
            keys[STATE] = f"{self.proprio_dim}-d proprio"
        key = "statistics key (optional)" if self.keyed_stats else "statistics key: none to send (one set of statistics)"
        return {**keys, PROMPT: "instruction", UNNORM_KEY: key}

    def read(self, message: bytes, max_bytes: int) -> Observation | Control:
        """One message as an observation (or a control), or a RequestError saying what is wrong."""
        try:
            payload = unpackb(message, max_bytes=max_bytes)
        except MsgpackNumpyError as error:
            raise RequestError(400, f"the message is not valid msgpack-numpy: {error}") from None
        if not isinstance(payload, dict):
            raise RequestError(400, f"a message is a map of observation keys (a dict), got a msgpack {type(payload).__name__}")
        if CTRL in payload:
            return Control(payload[CTRL])
        return self.observation(payload)

    def observation(self, payload: dict) -> Observation:
        accepted = self.keys
        unread = [key for key in payload if key not in accepted]
        if unread:
            # openpi's LIBERO client sends the wrist image and the state whatever the model: refused, as the HTTP
            # route refuses OFT's fields on an OpenVLA checkpoint, so that no input is silently dropped.
            known = [key for key in unread if isinstance(key, str) and key.startswith("observation/")]
            raise RequestError(400, f"{', '.join(map(repr, unread))}: not read by this server's {self.family} checkpoint "
                                    f"({'an input it lacks' if known else 'unknown keys'}); it reads "
                                    f"{', '.join(f'{k!r} ({v})' for k, v in accepted.items())}")
        images = {camera: _image(payload, image_key(camera, i == 0)) for i, camera in enumerate(self.cameras)}
        proprio = _proprio(payload, self.proprio_dim, self.family) if self.proprio_dim else None
        instruction = self.check_instruction(payload.get(PROMPT), PROMPT)
        key = self.resolve_key(payload.get(UNNORM_KEY), "a msgpack")
        # Last, once everything is known to be valid: the JPEG and Lanczos passes are the costly part.
        return Observation({camera: self.preprocess(image) for camera, image in images.items()}, instruction, proprio, key)


def _image(payload: dict, key: str) -> np.ndarray:
    return image_field(payload, key, IMAGE_HINT, f"a msgpack {type(payload.get(key)).__name__}")


def _proprio(payload: dict, size: int, family: str) -> np.ndarray:
    hint = f"a [{size}] float array (LIBERO: eef position, axis-angle, gripper joints), raw as the robot reads it"
    return proprio_field(payload, STATE, size, family, hint, f"a msgpack {type(payload.get(STATE)).__name__}")


def authorised(headers, api_key: str) -> bool:
    """openpi's `Authorization: Api-Key KEY` (or this server's `Bearer KEY`), compared in constant time."""
    scheme, _, given = headers.get("authorization", "").partition(" ")
    return scheme.lower() in ("api-key", "bearer") and hmac.compare_digest(given.strip().encode(), api_key.encode())


class OpenpiRoute:
    """The websocket endpoint at `/`: one session per connection, one answer per observation message."""

    def __init__(self, inputs: OpenpiInputs, registry, using, step, metadata: dict, api_key: str | None,
                 max_message_bytes: int, idle_timeout_s: float):
        self.inputs, self.registry, self.using, self.step = inputs, registry, using, step
        self.metadata, self.api_key, self.max_message_bytes = metadata, api_key, max_message_bytes
        self.idle_timeout_s = idle_timeout_s

    async def __call__(self, websocket: WebSocket) -> None:
        # Before accepting, before any model work: a browser page (it always sends Origin; robots' clients do
        # not) could otherwise drive a robot through any visitor's browser, and a wrong key gets nothing.
        origin = websocket.headers.get("origin")
        if origin is not None:
            return await _deny(websocket, 403, f"websocket connections from web pages are refused (Origin: {origin[:80]}); "
                                               "connect from a robot's client, which sends no Origin header")
        if self.api_key is not None and not authorised(websocket.headers, self.api_key):
            return await _deny(websocket, 401, "missing or wrong API key: send the header Authorization: Api-Key <key>")
        try:
            session = self.registry.open_connection()
        except RequestError as error:  # every session busy
            return await _deny(websocket, error.status, error.message)
        try:
            await websocket.accept()
            await websocket.send_bytes(packb({**self.metadata, "session": session.id}))
            await self._serve(websocket, session)
        except WebSocketDisconnect:
            pass
        finally:
            self.registry.close_connection(session)

    async def _serve(self, websocket: WebSocket, session) -> None:
        previous_ms = None  # the last answer's whole turn (receive to sent), as openpi's server reports it
        while True:
            try:
                # An open connection holds a session that is never evicted: one left silent must not hold it forever.
                message = await asyncio.wait_for(websocket.receive(), timeout=self.idle_timeout_s)
            except asyncio.TimeoutError:
                return await _fail(websocket, CLOSE_IDLE, f"no message for {self.idle_timeout_s:g} s (the server's session "
                                   "timeout): the connection closes, and its session with it; reconnect for a new episode")
            if message["type"] == "websocket.disconnect":
                return
            began = time.monotonic()
            data = message.get("bytes")
            if data is None:
                return await _fail(websocket, CLOSE_UNSUPPORTED, "a text frame: this server reads binary frames, each an "
                                   "observation packed with msgpack-numpy (openpi_client.msgpack_numpy.packb)")
            if len(data) > self.max_message_bytes:
                return await _fail(websocket, CLOSE_TOO_BIG,
                                   f"message of {len(data)} bytes exceeds the limit of {self.max_message_bytes} bytes")
            try:
                request = await run_in_threadpool(self.inputs.read, data, self.max_message_bytes)
            except RequestError as error:
                return await _fail(websocket, CLOSE_REFUSED, error.message)
            if isinstance(request, Control):
                if request.ack != "ignored":  # either end of an episode: the next query is a keyframe
                    async with self.using(session):
                        session.start_episode()
                await websocket.send_bytes(packb({"__ack__": request.ack}))
                continue
            async with self.using(session):
                started = time.monotonic()
                try:
                    chunk, batch = await run_in_threadpool(self.step, session, request)
                except Exception as error:
                    log.exception("policy step of session %s failed", session.id)
                    return await _fail(websocket, CLOSE_FAILED, f"the policy failed: {type(error).__name__}: {error}; "
                                                                "the connection closes, and its session with it")
                infer_ms = (time.monotonic() - started) * 1000.0
                last = session.policy.last
                ttf = {"session": session.id, "episode": session.episode, "step": last.step,
                       "keyframe": bool(last.is_keyframe), "batch": batch, "policy_ms": float(last.ms)}
            timing = {"infer_ms": infer_ms} if previous_ms is None else {"infer_ms": infer_ms, "prev_total_ms": previous_ms}
            await websocket.send_bytes(packb({"actions": chunk, "server_timing": timing, "ttf": ttf}))
            previous_ms = (time.monotonic() - began) * 1000.0


async def _deny(websocket: WebSocket, status: int, message: str) -> None:
    """Refuse the handshake: an HTTP answer with {"error": ...} where the ASGI server can send one (uvicorn), else
    a close before accepting, which the server answers 403."""
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(JSONResponse({"error": message}, status_code=status))
    else:
        await websocket.close(code=CLOSE_REFUSED, reason=message[:120])
    log.warning("websocket connection refused (%d): %s", status, message)


async def _fail(websocket: WebSocket, code: int, message: str) -> None:
    """openpi's server's way: the error as a text frame, then the connection closed."""
    log.warning("websocket message refused, closing (%d): %s", code, message)
    try:
        await websocket.send_text(message)
        await websocket.close(code=code, reason=CLOSE_REASONS[code])
    except (WebSocketDisconnect, RuntimeError, OSError):  # the client left first: nothing to tell
        log.info("the client left before the error reached it")
