"""An episode-aware policy server, compatible with OpenVLA's deploy API (`POST /act`).

OpenVLA's own server is stateless. TTF is not: every robot (a *session*) gets its own `OpenVLAPolicy`
over the shared weights, so two robots never see each other's tokens. Requests of one session run in
arrival order (a FIFO `asyncio.Lock`); one worker thread owns the model and runs the queries of different
sessions that arrive within a few milliseconds as one batched forward (`batcher.py`). Every request is
validated completely before its session is touched, so a rejected request never resets, advances or
re-instructs it.

Endpoints (see docs/serving.md):
    POST /act            {"image": json-numpy HxWx3 uint8, "instruction": str, "unnorm_key"?: str, "session"?: str}
                         or {"encoded": "<that payload as a json-numpy JSON string>"}; answers the action as a
                         json-numpy array (or, for the encoded form, as a json-numpy JSON string), like OpenVLA.
                         An OpenVLA-OFT checkpoint also takes "wrist_image" (as "image") and "state" (or
                         "proprio": 8 raw values), and "full_image" for "image", as OFT's deploy script sends
                         them. It answers the chunk as OFT's server does, a list of 8 actions, to a request with
                         "full_image", and as one [8, 7] array to one with "image". Each camera image first gets
                         OFT's server-side preprocessing (JPEG round trip and Lanczos-3 resize to 224 unless it
                         is 224x224, then the 0.9-area centre crop); OpenVLA's, like OpenVLA's server, none.
    POST /reset          {"session"?: str}: the session's next step starts a new episode (a keyframe).
    GET  /health         model, TTF setting, image preprocessing, statistics keys, live sessions.
    GET  /sessions       the live session ids.
    GET  /sessions/{id}  step count, episode, last step record and fusion statistics of one session.
    GET  /healthz        200, no key needed (openpi's server's probe).
    websocket /          openpi's websocket protocol (openpi.py): one session per connection, msgpack-numpy
                         observations with openpi's LIBERO keys, {"actions": [chunk, action_dim], ...} answers.
Errors answer 4xx (5xx for a failure inside the model) with {"error": "<what was wrong>", ...}; on the websocket,
a text frame with the message, then the connection closes.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import re
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from .client import DEFAULT_SESSION
from ..envs.preprocess import CROP_SCALE, IMAGE_SIZE, jpeg_decoder, prepare_deploy_image
from ..fusion import TTFConfig
from ..models.openvla.actions import resolve_unnorm_key
from ..models.openvla.checkpoint import Checkpoint
from ..policies import Observation, Policy, family_for, policy_for, refuse_unnorm_key, unnorm_keys_of
from ..settings import parse_setting
from .batcher import Batcher
from .errors import RequestError, image_field, proprio_field
from .jsonnumpy import JsonNumpyError, encode_array
from .jsonnumpy import dumps as jsonnumpy_dumps
from .jsonnumpy import loads as jsonnumpy_loads
from .openpi import OpenpiInputs, OpenpiRoute, image_key

log = logging.getLogger("ttf_vla.serving")

SESSION_ID = re.compile(r"[A-Za-z0-9._:@-]{1,128}")
MAX_INSTRUCTION_CHARS = 2048  # far above any task instruction; the token limit is checked after this
ROUTES = "POST /act, POST /reset, GET /health, GET /healthz, GET /sessions, GET /sessions/{id}, websocket /"
OPEN_ROUTES = ("/health", "/healthz")  # a robot can check the server is up without the key
IMAGE_HINT = 'an HxWx3 uint8 RGB array in json-numpy form ({"__numpy__": base64, "dtype": "|u1", "shape": [H, W, 3]})'


@dataclass
class ActRequest:
    session: str
    observation: Observation  # each camera's image as the server prepared it, the instruction, the key, the proprio
    encoded: bool
    chunk_as_list: bool = False  # OpenVLA-OFT's answer form: the chunk as a list of its actions

    @property
    def instruction(self) -> str:
        return self.observation.instruction


@dataclass
class Session:
    """One episode stream: a policy with its own TTF state, and what the server knows about it."""

    id: str
    policy: Policy
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    instruction: str | None = None
    episode: int = 0
    steps_total: int = 0
    pending: int = 0  # requests inside or waiting for `lock`
    connection: bool = False  # an open websocket connection's own session: never swept or evicted while open
    last_used: float = field(default_factory=time.monotonic)

    def start_episode(self) -> None:
        if self.policy.step:
            self.episode += 1
        self.policy.reset()

    def step(self, request: ActRequest, batcher: Batcher) -> tuple[np.ndarray, int]:
        """The chunk, and the size of the batch that computed it."""
        if request.instruction != self.instruction:
            self.start_episode()  # a new instruction is a new episode
            self.instruction = request.instruction
        try:
            chunk, batch = batcher.infer(self.policy, request.observation)
        except Exception:
            self.policy.reset()  # TTF may have taken half a step: never continue from that
            raise
        self.steps_total += 1
        return chunk, batch

    def info(self) -> dict:
        last = None if self.policy.last is None else {**self.policy.last.to_json(), "batch": self.policy.last.batch}
        return {
            "session": self.id,
            "episode": self.episode,
            "step": self.policy.step,
            "steps_total": self.steps_total,
            "instruction": self.instruction,
            "idle_s": round(time.monotonic() - self.last_used, 3),
            "last": last,
            "stats": self.policy.stats.to_dict(),
        }


@dataclass(frozen=True)
class ImagePreprocessing:
    """What the server does to each camera image before the checkpoint's image processor: what the family's
    own deploy server does. OpenVLA's passes the image to the processor (bicubic resize to 224, no crop);
    OpenVLA-OFT's (`prepare_images_for_vla`) makes the JPEG round trip and Lanczos-3 resize to 224 unless
    the image is 224x224, then, with `center_crop` (its default), the 0.9-area centre crop."""

    family: str  # whose deploy server it reproduces
    prepares: bool  # whether that server prepares each image (OFT's) or hands it on as it came (OpenVLA's)
    center_crop: bool

    @classmethod
    def for_checkpoint(cls, family, center_crop: bool | None = None) -> "ImagePreprocessing":
        prepares = family.deploy_prepares_images
        if center_crop and not prepares:
            raise ValueError(f"center_crop is OpenVLA-OFT's server preprocessing; {family.title}'s deploy server crops nothing "
                             "(send frames prepared as the checkpoint expects them)")
        return cls(family.title, prepares, prepares if center_crop is None else bool(center_crop))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return prepare_deploy_image(image, self.center_crop) if self.prepares else image

    def to_dict(self) -> dict:
        if not self.prepares:
            return {"as": f"{self.family}'s deploy.py", "steps": [], "center_crop": None}
        steps = [f"JPEG round trip + Lanczos-3 resize to {IMAGE_SIZE} unless {IMAGE_SIZE}x{IMAGE_SIZE}"]
        if self.center_crop:
            steps.append(f"centre crop of area {CROP_SCALE}, resized to {IMAGE_SIZE}")
        return {"as": f"{self.family}'s deploy.py, center_crop={self.center_crop}", "steps": steps,
                "center_crop": CROP_SCALE if self.center_crop else None, "jpeg_decoder": jpeg_decoder()}


class SessionRegistry:
    """Live sessions by id. Used from the event loop only, so it needs no lock of its own.

    Policy when the table is full: the least recently used idle session is evicted, so throw-away ids can
    never lock a robot out; 503 only when every session has a request in flight.
    """

    def __init__(self, make_policy, timeout_s: float, max_sessions: int):
        self.make_policy, self.timeout_s, self.max_sessions = make_policy, timeout_s, max_sessions
        self.sessions: dict[str, Session] = {}
        self._connections = 0  # websocket connections opened, for their session ids

    def get(self, session_id: str, create: bool) -> Session:
        self.sweep()
        session = self.sessions.get(session_id)
        if session is None:
            if not create:
                raise RequestError(404, f"unknown session {session_id!r} (never used, or dropped after {self.timeout_s:g} s idle)")
            if len(self.sessions) >= self.max_sessions and not self._evict_least_recently_used():
                raise RequestError(503, f"all {self.max_sessions} sessions have a request in flight (or an open websocket "
                                        "connection); retry shortly")
            session = self.sessions[session_id] = Session(session_id, self.make_policy())
            log.info("session %s created", session_id)
        return session

    def _evict_least_recently_used(self) -> bool:
        """Make room: drop the idle session (no request in flight) used longest ago. A full table then never
        locks a new robot out; the evicted robot's next request starts a new episode (a keyframe)."""
        idle = [session for session in self.sessions.values() if not session.pending and not session.connection]
        if not idle:
            return False
        oldest = min(idle, key=lambda session: session.last_used)
        del self.sessions[oldest.id]
        log.warning("session %s evicted (least recently used) to make room for a new one", oldest.id)
        return True

    def sweep(self) -> None:
        """Drop sessions idle longer than the timeout (never one with a request in flight)."""
        now = time.monotonic()
        for session_id, session in list(self.sessions.items()):
            if not session.pending and not session.connection and now - session.last_used > self.timeout_s:
                del self.sessions[session_id]
                log.info("session %s dropped after %.0f s idle", session_id, now - session.last_used)

    def open_connection(self) -> Session:
        """A websocket connection's session, under an id no HTTP request can name (`#` is outside SESSION_ID),
        so no other client can drive or reset it; it lives as long as the connection."""
        self._connections += 1
        session = self.get(f"ws#{self._connections}", create=True)
        session.connection = True
        return session

    def close_connection(self, session: Session) -> None:
        if self.sessions.get(session.id) is session:
            del self.sessions[session.id]
            log.info("session %s closed with its connection", session.id)


def create_app(
    checkpoint,  # a loaded checkpoint of any family (policies.registry)
    ttf: TTFConfig | str | None = "real-robot",
    session_timeout_s: float = 600.0,
    max_body_bytes: int = 16 * 1024 * 1024,
    max_sessions: int = 64,
    api_key: str | None = None,
    max_instruction_chars: int = MAX_INSTRUCTION_CHARS,
    max_batch: int = 8,
    batch_window_ms: float = 5.0,
    center_crop: bool | None = None,
    unnorm_key: str | None = None,
) -> FastAPI:
    """The FastAPI app serving `checkpoint` (OpenVLA, or OpenVLA-OFT) with TTF setting `ttf` (`off`/None for the
    plain model).

    center_crop: OpenVLA-OFT's server-side centre crop (None: the family's deploy default, on for OFT, off for
        OpenVLA); False for robots that send frames already cropped. OpenVLA refuses True.
    unnorm_key: the statistics key of requests that name none (OFT's clients never do: its deploy server takes
        the key from its own configuration).

    api_key: when set, every route but `/health` and `/healthz` needs `Authorization: Bearer <api_key>` (else
        401), and the websocket's handshake openpi's `Authorization: Api-Key <api_key>` (or the Bearer form).
    max_body_bytes: the largest request body, and the largest websocket message.
    max_instruction_chars: instructions longer than this (hence over 4x this in UTF-8 bytes) are refused
        before they are tokenised.
    max_batch, batch_window_ms: queries of up to `max_batch` sessions that arrive within `batch_window_ms` of
        the first run as one forward (1: one forward per query, in arrival order).
    """
    if api_key is not None and not api_key:
        raise ValueError("api_key must be a non-empty string (or None for no authentication)")
    family = family_for(checkpoint)
    # Fail now, not at the first request, if the setting is invalid or the model cannot run it.
    ttf = parse_setting(ttf)  # read once, at the start; every session's policy takes the object
    probe = policy_for(checkpoint, setting=ttf)
    setting, cameras, proprio_dim = probe.setting, probe.cameras, probe.proprio_dim
    # A request names the first camera "image" (OpenVLA's name) or "full_image" (OFT's), the others "<camera>_image".
    fields = {camera: f"{camera}_image" for camera in cameras[1:]}
    unnorm_keys = unnorm_keys_of(checkpoint)  # None: one set of statistics (pi0's), requests name no key
    refuse_unnorm_key(checkpoint, unnorm_key, "--unnorm-key")
    if unnorm_key is not None:
        unnorm_key = resolve_unnorm_key(checkpoint.norm_stats, unnorm_key)
    preprocess = ImagePreprocessing.for_checkpoint(family, center_crop)
    batcher = Batcher(max_batch, batch_window_ms)
    registry = SessionRegistry(lambda: policy_for(checkpoint, setting=ttf), session_timeout_s, max_sessions)

    app = FastAPI(title="ttf-vla policy server", description=__doc__)
    app.state.registry = registry
    app.state.batcher = batcher
    app.state.max_message_bytes = max_body_bytes  # a websocket message's limit too (serve_in_thread, serve)

    @app.exception_handler(RequestError)
    async def _refused(request: Request, error: RequestError) -> JSONResponse:
        return JSONResponse({"error": error.message, **error.extra}, status_code=error.status)

    @app.exception_handler(StarletteHTTPException)
    async def _framework_error(request: Request, error: StarletteHTTPException) -> JSONResponse:
        # The framework's own answers (unknown route 404, wrong method 405) in the server's one error format.
        message = {404: f"no route {request.url.path}; routes: {ROUTES}", 405: f"{request.method} is not allowed on {request.url.path}"}
        return JSONResponse({"error": message.get(error.status_code, str(error.detail))}, status_code=error.status_code,
                            headers=getattr(error, "headers", None))

    @app.middleware("http")
    async def _authenticate(request: Request, call_next):
        if api_key is not None and request.url.path not in OPEN_ROUTES:
            scheme, _, given = request.headers.get("authorization", "").partition(" ")
            if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), api_key.encode()):
                return JSONResponse({"error": "missing or wrong API key: send the header Authorization: Bearer <key>"},
                                    status_code=401, headers={"WWW-Authenticate": "Bearer"})
        return await call_next(request)

    async def read_json(request: Request) -> dict:
        """The body as a JSON object, parsed in the thread pool: a large body never holds the event loop."""
        body = await read_body(request)
        return await run_in_threadpool(_parse_object, body, "request body")

    async def read_body(request: Request) -> bytes:
        # An oversized body is still read to its end (up to 8x the limit, without keeping it): simple
        # clients send the whole body before reading the answer, and would see a broken pipe, not the 413.
        body, size = bytearray(), 0
        async for chunk in request.stream():
            size += len(chunk)
            if size <= max_body_bytes:
                body += chunk
            elif size > 8 * max_body_bytes:
                break
        if size > max_body_bytes:
            got = f"more than {8 * max_body_bytes}" if size > 8 * max_body_bytes else str(size)
            raise RequestError(413, f"request body of {got} bytes exceeds the limit of {max_body_bytes} bytes")
        return bytes(body) or b"{}"

    def check_instruction(instruction, name: str) -> str:
        """The instruction (HTTP's "instruction", openpi's "prompt"), or a 400 naming the field."""
        if not isinstance(instruction, str) or not instruction.strip():
            raise RequestError(400, f'"{name}" must be a non-empty string, got {_preview(instruction)}')
        # Checked before tokenising, so its cost is bounded; at most 4 UTF-8 bytes per character, this bounds the bytes too.
        if len(instruction) > max_instruction_chars:
            raise RequestError(400, f'"{name}" is too long: {len(instruction)} characters, at most {max_instruction_chars}')
        prompt_tokens, max_prompt_tokens = family.prompt_length(checkpoint, instruction)
        if prompt_tokens > max_prompt_tokens:
            raise RequestError(400, f'"{name}" is too long: its prompt has {prompt_tokens} tokens, the model takes at most {max_prompt_tokens}')
        return instruction

    def resolve_key(key, wire: str) -> str | None:
        """The statistics key a request names, else the server's, else the checkpoint's only one (None where the
        checkpoint carries one set of statistics and the request names none). `wire`: how the request came ("a
        JSON", "a msgpack"), to name what it sent."""
        if key is not None and not isinstance(key, str):
            raise RequestError(400, f'"unnorm_key" must be a string, got {wire} {_json_type(key)}', unnorm_keys=unnorm_keys)
        if unnorm_keys is None:
            if key is not None:
                raise RequestError(400, f'"unnorm_key" {key!r}: this {family.title} checkpoint carries one set of statistics, '
                                        'not one per dataset; send no unnorm_key', unnorm_keys=None)
            return None
        try:
            return resolve_unnorm_key(checkpoint.norm_stats, unnorm_key if key is None else key)
        except ValueError as error:
            hint = " (or start the server with --unnorm-key)" if key is None and unnorm_key is None else ""
            raise RequestError(400, f"{error}{hint}", unnorm_keys=unnorm_keys) from None

    def parse_act(payload: dict) -> ActRequest:
        encoded = "encoded" in payload
        if encoded:
            if set(payload) != {"encoded"} or not isinstance(payload["encoded"], str):
                raise RequestError(400, 'the encoded form is {"encoded": "<json-numpy JSON string of the payload>"} and nothing else')
            payload = _parse_object(payload["encoded"], '"encoded"')
        if "image" in payload and "full_image" in payload:
            raise RequestError(400, 'send the image once: "image" (OpenVLA\'s name) or "full_image" (OpenVLA-OFT\'s)')
        oft_form = "full_image" in payload  # OFT's deploy field names: OFT's answer form too
        images = {cameras[0]: _image(payload, "full_image" if oft_form else "image")}
        images.update({camera: _image(payload, field) for camera, field in fields.items()})
        proprio = _proprio(payload, proprio_dim, family.title) if proprio_dim else None
        unread = ({"wrist_image"} - set(fields.values())) | (set() if proprio_dim else {"state", "proprio"})
        extra = sorted(unread & set(payload))
        if extra:
            raise RequestError(400, f"{', '.join(extra)}: OpenVLA-OFT inputs, and this server runs an {family.title} "
                                    "checkpoint, which does not read them")
        instruction = check_instruction(payload.get("instruction"), "instruction")
        key = resolve_key(payload.get("unnorm_key"), "a JSON")
        session = _session_id(payload)
        # Last, once everything is known to be valid: the JPEG and Lanczos passes are the costly part.
        images = {camera: preprocess(image) for camera, image in images.items()}
        chunked = probe.chunk_size > 1
        return ActRequest(session, Observation(images, instruction, proprio, key), encoded, chunk_as_list=chunked and oft_form)

    @contextlib.asynccontextmanager
    async def using(session: Session):
        """Hold `session` in arrival order; it is not dropped while a request waits for it or runs."""
        session.pending += 1
        try:
            async with session.lock:
                yield session
        finally:
            session.pending -= 1
            session.last_used = time.monotonic()

    @app.post("/act")
    async def act(request: Request) -> JSONResponse:
        # Parsing and tokenising run in the thread pool, so no payload holds the event loop (other robots);
        # everything is checked before the session is touched.
        act_request = await run_in_threadpool(parse_act, await read_json(request))
        async with using(registry.get(act_request.session, create=True)) as session:
            try:
                chunk, batch = await run_in_threadpool(session.step, act_request, batcher)
            except Exception as error:
                log.exception("policy step of session %s failed", session.id)
                raise RequestError(500, f"the policy failed: {type(error).__name__}: {error}; the session was reset") from None
            headers = {
                "X-TTF-Session": session.id,
                "X-TTF-Episode": str(session.episode),
                "X-TTF-Step": str(session.policy.last.step),
                "X-TTF-Keyframe": "1" if session.policy.last.is_keyframe else "0",
                "X-TTF-Ms": f"{session.policy.last.ms:.3f}",  # the policy's own time (its batch's), without HTTP
                "X-TTF-Batch": str(batch),
            }
        # OpenVLA answers the array itself, or for the encoded form the json-numpy string of it: its one action,
        # or a policy's whole chunk. OFT's server answers the chunk as a list of its actions (`get_vla_action`),
        # each a [7] float64 array, the same two ways.
        action = chunk[0] if probe.chunk_size == 1 else chunk
        answer = list(action) if act_request.chunk_as_list else action
        if act_request.encoded:
            content = jsonnumpy_dumps(answer)
        else:
            content = [encode_array(a) for a in answer] if act_request.chunk_as_list else encode_array(answer)
        return JSONResponse(content, headers=headers)

    @app.post("/reset")
    async def reset(request: Request) -> dict:
        session_id = _session_id(await read_json(request))
        async with using(registry.get(session_id, create=True)) as session:
            session.start_episode()
            return {"session": session.id, "episode": session.episode, "step": session.policy.step}

    @app.get("/health")
    async def health() -> dict:
        registry.sweep()
        return {
            "status": "ok",
            "checkpoint": str(checkpoint.path) if checkpoint.path is not None else None,
            "ttf": setting.to_dict() if setting.kind != "off" else None,  # TTF fields + the reuse kind
            "unnorm_keys": unnorm_keys,
            "default_unnorm_key": unnorm_key,
            # What the policy reads and answers (policies.base): a client that drives it needs no family test.
            "policy": {"family": family.name, "cameras": list(cameras), "proprio_dim": proprio_dim,
                       "chunk_size": probe.chunk_size, "action_dim": probe.action_dim, "execute": probe.execute},
            "preprocessing": preprocess.to_dict(),  # what the server does to each image before the processor
            "sessions": len(registry.sessions),
            "session_timeout_s": session_timeout_s,
            "max_body_bytes": max_body_bytes,
            "max_instruction_chars": max_instruction_chars,
            "auth": api_key is not None,
            "batching": {"max_batch": max_batch, "window_ms": batch_window_ms, **batcher.stats.to_dict()},
        }

    @app.get("/sessions")
    async def sessions() -> dict:
        registry.sweep()
        return {"sessions": sorted(registry.sessions)}

    @app.get("/sessions/{session_id}")
    async def session_info(session_id: str) -> dict:
        async with using(registry.get(session_id, create=False)) as session:
            return session.info()

    @app.get("/healthz")
    async def healthz() -> dict:
        return {"status": "ok"}  # openpi's server's probe; /health says more

    # openpi's websocket protocol (openpi.py), on this port: what a client may need to know comes first.
    openpi_inputs = OpenpiInputs(family.title, cameras, proprio_dim, check_instruction, resolve_key, preprocess,
                                 keyed_stats=unnorm_keys is not None)
    metadata = {
        "server": "ttf-vla", "family": family.title, "cameras": list(cameras), "observation_keys": openpi_inputs.keys,
        "image_keys": {camera: image_key(camera, i == 0) for i, camera in enumerate(cameras)},
        "proprio_dim": proprio_dim, "action_dim": probe.action_dim, "chunk_size": probe.chunk_size, "execute": probe.execute,
        "ttf": setting.to_dict() if setting.kind != "off" else None, "unnorm_keys": unnorm_keys,
        "default_unnorm_key": unnorm_key, "preprocessing": preprocess.to_dict(), "max_message_bytes": max_body_bytes,
    }
    openpi_route = OpenpiRoute(openpi_inputs, registry, using,
                               lambda session, observation: session.step(ActRequest(session.id, observation, False), batcher),
                               metadata, api_key, max_body_bytes, session_timeout_s)

    @app.websocket("/")
    async def openpi_socket(websocket: WebSocket) -> None:
        await openpi_route(websocket)

    return app


def _parse_object(text: bytes | str, what: str) -> dict:
    try:
        payload = jsonnumpy_loads(text)
    except JsonNumpyError as error:
        raise RequestError(400, f"{what} holds a bad json-numpy array: {error}") from None
    except (ValueError, RecursionError) as error:
        raise RequestError(400, f"{what} is not valid JSON: {error}") from None
    if not isinstance(payload, dict):
        raise RequestError(400, f"{what} must be a JSON object, got a JSON {_json_type(payload)}")
    return payload


def _image(payload: dict, name: str) -> np.ndarray:
    return image_field(payload, name, IMAGE_HINT, f"a JSON {_json_type(payload.get(name))}")


def _proprio(payload: dict, size: int, family: str) -> np.ndarray:
    """The proprio: "state" (OpenVLA-OFT's deploy script's name) or "proprio", raw, as a json-numpy array or a JSON
    list."""
    if "state" in payload and "proprio" in payload:
        raise RequestError(400, 'send the proprio once: "state" (OpenVLA-OFT\'s name) or "proprio"')
    name = "proprio" if "proprio" in payload else "state"
    hint = f"{size} numbers (eef position, axis-angle, finger joints) as a JSON list or a json-numpy array"
    return proprio_field(payload, name, size, family, hint, _preview(payload.get(name)))


def _session_id(payload: dict) -> str:
    session = payload.get("session", DEFAULT_SESSION)
    if not isinstance(session, str) or not SESSION_ID.fullmatch(session):
        raise RequestError(400, f'"session" must be 1-128 characters of A-Z a-z 0-9 . _ : @ -, got {_preview(session)}')
    return session


def _preview(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _json_type(value) -> str:
    if isinstance(value, np.generic):
        return "json-numpy scalar"
    return {dict: "object", list: "array", str: "string", bool: "boolean", type(None): "null"}.get(type(value), "number")


@contextlib.contextmanager
def serve_in_thread(app: FastAPI, host: str = "127.0.0.1", port: int = 0, timeout_s: float = 10.0) -> Iterator[str]:
    """Run `app` with uvicorn in a background thread (port 0 = a free one); yields its base URL, stops it on exit."""
    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off", ws_max_size=_ws_max_size(app)))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="ttf-vla-server", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + timeout_s
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the policy server did not start on {host}:{port} within {timeout_s:g} s")
            time.sleep(0.01)
        yield f"http://{host}:{sock.getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout_s)
        sock.close()


def serve(checkpoint: Checkpoint, host: str = "127.0.0.1", port: int = 8000, log_level: str = "info", **app_options) -> None:
    """Serve until interrupted (what `ttf-vla serve` runs)."""
    import uvicorn

    app = create_app(checkpoint, **app_options)
    uvicorn.run(app, host=host, port=port, log_level=log_level, ws_max_size=_ws_max_size(app))


def _ws_max_size(app: FastAPI) -> int:
    """uvicorn's own websocket limit: twice the server's, so that a message up to there gets the server's clear
    error (a text frame), and one beyond is cut off by the protocol (close 1009) before it is buffered."""
    return 2 * app.state.max_message_bytes
