"""A small client for `ttf-vla serve` (the standard library and numpy: no extra needed).

    client = PolicyClient("http://127.0.0.1:8000", session="franka-1")  # api_key=... if the server needs one
    client.reset()                                   # new episode: the next step is a keyframe
    action = client.act(image, "pick up the ketchup", unnorm_key="libero_object_no_noops")
    client.last                                      # {"session", "episode", "step", "keyframe", "policy_ms", "batch"}
    client.session_info()["stats"]["fusion_rate"]

A `PolicyClient` is a policy (`policies.base`): `infer(Observation)` answers the chunk and `reset()` starts an
episode, and it declares what the server's policy reads (`cameras`, `proprio_dim`, `chunk_size`, `execute`,
from /health), so the robot control loop drives it or an in-process policy alike. `act` is OpenVLA's call (one
image, one action). One client is one robot: it is not meant to be shared between threads.
"""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.parse
import urllib.request
from email.message import Message

import numpy as np

from .jsonnumpy import encode_array, loads

DEFAULT_SESSION = "default"  # the session of requests that name none, as on the server
API_KEY_ENV = "TTF_VLA_API_KEY"  # the server's key, when neither `serve --api-key` nor the client names one


class PolicyServerError(RuntimeError):
    """The server answered with an error status; `message` is its explanation, `body` its JSON answer."""

    def __init__(self, status: int, message: str, body: dict | None = None):
        super().__init__(f"policy server answered {status}: {message}")
        self.status = status
        self.message = message
        self.body = body or {}


class PolicyClient:
    def __init__(self, url: str = "http://127.0.0.1:8000", session: str | None = None, timeout_s: float = 30.0,
                 api_key: str | None = None):
        """api_key: the server's key (`ttf-vla serve --api-key`); default: the TTF_VLA_API_KEY environment variable."""
        self.url = url.rstrip("/")
        self.session = session
        self.api_key = api_key or os.environ.get(API_KEY_ENV) or None
        self.timeout_s = timeout_s
        self.last: dict | None = None
        # No proxies: a robot talks to its policy server directly, whatever http_proxy says.
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        self._declared: dict | None = None

    @property
    def declared(self) -> dict:
        """What the server's policy reads and answers (its /health "policy"), read once."""
        if self._declared is None:
            policy = self.health().get("policy")
            if not isinstance(policy, dict):
                raise PolicyServerError(200, "the server's /health does not say what its policy reads (an older "
                                             "ttf-vla serve?): use act() for a one-camera OpenVLA server")
            self._declared = policy
        return self._declared

    cameras = property(lambda self: tuple(self.declared["cameras"]))
    proprio_dim = property(lambda self: int(self.declared["proprio_dim"]))
    chunk_size = property(lambda self: int(self.declared["chunk_size"]))
    execute = property(lambda self: int(self.declared["execute"]))
    batchable = False  # one client, one session: the server batches sessions itself

    def infer(self, observation) -> np.ndarray:
        """[chunk, action_dim]: the server's answer to one observation (`policies.base.Observation`)."""
        cameras = self.cameras
        missing = [c for c in cameras if observation.images.get(c) is None]
        if missing:
            raise ValueError(f"the server's policy reads the cameras {', '.join(cameras)}; the observation has no "
                             f"{', '.join(missing)} image")
        payload = {"image": encode_array(np.asarray(observation.images[cameras[0]])), "instruction": observation.instruction,
                   **{f"{c}_image": encode_array(np.asarray(observation.images[c])) for c in cameras[1:]}}
        if self.proprio_dim:
            if observation.proprio is None:
                raise ValueError(f"the server's policy reads a {self.proprio_dim}-d proprio; the observation has none")
            payload["proprio"] = [float(v) for v in np.asarray(observation.proprio, dtype=np.float64).reshape(-1)]
        if observation.unnorm_key is not None:
            payload["unnorm_key"] = observation.unnorm_key
        body, headers = self._request("POST", "/act", self._with_session(payload))
        chunk = loads(body)
        if isinstance(chunk, np.ndarray) and chunk.ndim == 1:
            chunk = chunk[None]  # OpenVLA answers one action: a chunk of one
        if not isinstance(chunk, np.ndarray) or chunk.ndim != 2 or chunk.shape[0] != self.chunk_size:
            raise PolicyServerError(200, f"expected a [{self.chunk_size}, action_dim] chunk, got {chunk!r}")
        self._remember(headers)
        return chunk

    def act(self, image, instruction: str, unnorm_key: str | None = None) -> np.ndarray:
        payload = {"image": encode_array(np.asarray(image)), "instruction": instruction}
        if unnorm_key is not None:
            payload["unnorm_key"] = unnorm_key
        body, headers = self._request("POST", "/act", self._with_session(payload))
        action = loads(body)
        if not isinstance(action, np.ndarray) or action.shape != (7,):
            raise PolicyServerError(200, f"expected a 7-d action array, got {action!r}")
        self._remember(headers)
        return action

    def _remember(self, headers: Message) -> None:
        self.last = {
            "session": headers.get("X-TTF-Session"),
            "episode": int(headers.get("X-TTF-Episode", -1)),
            "step": int(headers.get("X-TTF-Step", -1)),
            "keyframe": headers.get("X-TTF-Keyframe") == "1",
            "policy_ms": float(headers.get("X-TTF-Ms", "nan")),
            "batch": int(headers.get("X-TTF-Batch", 1)),  # sessions whose queries shared this forward
        }

    def reset(self) -> dict:
        """Start a new episode of this client's session."""
        self.last = None
        return json.loads(self._request("POST", "/reset", self._with_session({}))[0])

    def session_info(self) -> dict:
        session = urllib.parse.quote(self.session or DEFAULT_SESSION, safe="")
        return json.loads(self._request("GET", f"/sessions/{session}")[0])

    def health(self) -> dict:
        return json.loads(self._request("GET", "/health")[0])

    def _with_session(self, payload: dict) -> dict:
        return payload if self.session is None else {**payload, "session": self.session}

    def _request(self, method: str, path: str, payload: dict | None = None) -> tuple[bytes, Message]:
        data = None if payload is None else json.dumps(payload).encode()
        request = urllib.request.Request(self.url + path, data=data, method=method)
        if data is not None:
            request.add_header("Content-Type", "application/json")
        if self.api_key:
            request.add_header("Authorization", f"Bearer {self.api_key}")
        try:
            with self._opener.open(request, timeout=self.timeout_s) as response:
                return response.read(), response.headers  # case-insensitive
        except urllib.error.HTTPError as error:
            raw = error.read()
            try:
                body = json.loads(raw)
            except ValueError:
                body = {}
            message = body.get("error") or body.get("detail") or raw.decode(errors="replace")[:500]
            raise PolicyServerError(error.code, str(message), body) from None
