"""openpi's websocket protocol on `ttf-vla serve`'s port: openpi's own client (`openpi_client` 0.1.2, installed by
the Makefile's dev step with --no-deps) against a live server, in openpi's LIBERO loop."""

from __future__ import annotations

import collections
import json
import time
import urllib.error
import urllib.parse
import urllib.request

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
websockets = pytest.importorskip("websockets")
client_policy = pytest.importorskip("openpi_client.websocket_client_policy")
import websockets.sync.client  # noqa: E402

from ttf_vla.envs.preprocess import prepare_deploy_image  # noqa: E402
from ttf_vla.policies import Observation, OFTPolicy, OpenVLAPolicy  # noqa: E402
from ttf_vla.serving.msgpack_numpy import packb, unpackb  # noqa: E402
from ttf_vla.serving.server import create_app, serve_in_thread  # noqa: E402

# openpi-client 0.1.2 calls websockets' connect() without a `with`, which websockets 17 deprecates (and still runs).
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

KEY = "libero_object_no_noops"
PROMPT = "pick up the milk and place it in the basket"
_OPENER = urllib.request.build_opener(urllib.request.ProxyHandler({}))


class FakeLibero:
    """A stand-in for openpi's LIBERO loop's env: 224x224 renders (already rotated and resized, as main.py sends
    them), a block that moves with the executed actions, an 8-d state."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self.x, self.executed = 20, []

    def observe(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        image = np.full((224, 224, 3), 90, np.uint8)
        image[80:120, self.x : self.x + 30] = (200, 40, 40)
        wrist = np.roll(image, 50, axis=0) // 2 + 30
        state = np.concatenate([[self.x / 224.0, 0.1, 0.3], self.rng.normal(0, 0.05, 3), [0.04, -0.04]])
        return image, wrist, state

    def step(self, action: list) -> None:
        assert len(action) == 7
        self.executed.append(action)
        self.x = (self.x + 6) % 180


def libero_episode(client, env: FakeLibero, max_steps: int, replan_steps: int = 5) -> tuple[list, list]:
    """openpi's examples/libero/main.py loop: query when the plan is empty, run the chunk's first
    `replan_steps` actions. Returns the observations sent and the answers."""
    action_plan, sent, answers = collections.deque(), [], []
    for _ in range(max_steps):
        image, wrist, state = env.observe()
        if not action_plan:
            element = {"observation/image": image, "observation/wrist_image": wrist, "observation/state": state,
                       "prompt": PROMPT}
            answer = client.infer(element)
            action_chunk = answer["actions"]
            assert len(action_chunk) >= replan_steps
            action_plan.extend(action_chunk[:replan_steps])
            sent.append(element)
            answers.append(answer)
        env.step(action_plan.popleft().tolist())
    return sent, answers


def oft_reference(policy, element: dict) -> np.ndarray:
    """What the policy itself answers, the images prepared as the HTTP route prepares them (OFT deploy's)."""
    images = {"primary": prepare_deploy_image(element["observation/image"], True),
              "wrist": prepare_deploy_image(element["observation/wrist_image"], True)}
    return policy.infer(Observation(images, element["prompt"], element["observation/state"], KEY))


def get(url: str, path: str, headers: dict | None = None) -> tuple[int, dict]:
    request = urllib.request.Request(url + path, headers=headers or {})
    try:
        with _OPENER.open(request, timeout=30) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read())


def session_info(url: str, session: str) -> dict:
    status, body = get(url, "/sessions/" + urllib.parse.quote(session, safe=""))
    assert status == 200, body
    return body


def gone(url: str, session: str, headers: dict | None = None) -> bool:
    """Whether the session left the table (the server drops it right after the connection's close)."""
    for _ in range(100):
        if session not in get(url, "/sessions", headers)[1]["sessions"]:
            return True
        time.sleep(0.05)
    return False


def port_of(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


@pytest.fixture(scope="module")
def oft_checkpoint():
    from ttf_vla.models.oft import random_oft_checkpoint

    return random_oft_checkpoint("tiny", seed=0)


@pytest.fixture(scope="module")
def oft_ws(oft_checkpoint):
    app = create_app(oft_checkpoint, "libero", unnorm_key=KEY, max_body_bytes=400_000)  # openpi's clients send no key
    with serve_in_thread(app) as url:
        yield url


def test_openpi_client_runs_a_libero_loop_and_gets_the_policys_own_chunks(oft_ws, oft_checkpoint):
    url = oft_ws
    client = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(url))
    meta = client.get_server_metadata()
    assert {k: meta[k] for k in ("server", "family", "cameras", "proprio_dim", "action_dim", "chunk_size")} == {
        "server": "ttf-vla", "family": "OpenVLA-OFT", "cameras": ["primary", "wrist"], "proprio_dim": 8,
        "action_dim": 7, "chunk_size": 8}
    assert meta["image_keys"] == {"primary": "observation/image", "wrist": "observation/wrist_image"}
    assert meta["ttf"]["keyframe"] == 3 and meta["default_unnorm_key"] == KEY
    session = meta["session"]
    assert session.startswith("ws#") and session in get(url, "/sessions")[1]["sessions"]

    reference = OFTPolicy(oft_checkpoint, setting="libero")
    sent, answers = libero_episode(client, FakeLibero(0), max_steps=20)  # 4 queries of 5 actions
    assert len(sent) == 4
    for i, (element, answer) in enumerate(zip(sent, answers)):
        assert answer["actions"].shape == (8, 7) and answer["actions"].dtype == np.float64
        np.testing.assert_array_equal(answer["actions"], oft_reference(reference, element), err_msg=f"query {i}")
        assert answer["ttf"]["step"] == i and answer["ttf"]["keyframe"] == (i % 3 == 0)  # TTF ran: K = 3
        assert answer["ttf"]["session"] == session and answer["ttf"]["episode"] == 0
        # openpi's server_timing: the previous turn's total from the second answer on.
        assert set(answer["server_timing"]) == ({"infer_ms"} if i == 0 else {"infer_ms", "prev_total_ms"})
        assert answer["server_timing"]["infer_ms"] > 0
    assert session_info(url, session)["step"] == 4

    # A newer client's episode_start: the session's next query is a keyframe, a new episode, as a fresh policy's.
    assert client.infer({"__ctrl__": "episode_start", "__experiment__": "libero", "__task__": PROMPT,
                         "__episode_id__": 1}) == {"__ack__": "episode_start"}
    info = session_info(url, session)
    assert (info["episode"], info["step"], info["last"]) == (1, 0, None)
    reference.reset()
    sent, answers = libero_episode(client, FakeLibero(1), max_steps=10)
    assert [a["ttf"]["keyframe"] for a in answers] == [True, False] and answers[0]["ttf"]["episode"] == 1
    for element, answer in zip(sent, answers):
        np.testing.assert_array_equal(answer["actions"], oft_reference(reference, element))
    assert session_info(url, session)["last"]["keyframe"] is False and session_info(url, session)["step"] == 2
    assert client.infer({"__ctrl__": "episode_end", "__success__": True}) == {"__ack__": "episode_end"}
    assert session_info(url, session)["step"] == 0  # the episode is over: the next query is a keyframe
    assert client.infer({"__ctrl__": "pause"}) == {"__ack__": "ignored"}

    client._ws.close()  # 0.1.2 has no close(); an episode (or a run) ends with its connection
    assert gone(url, session)
    assert get(url, "/healthz") == (200, {"status": "ok"})


def test_a_second_connection_is_a_session_of_its_own(oft_ws, oft_checkpoint):
    first = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(oft_ws))
    second = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(oft_ws))
    assert first.get_server_metadata()["session"] != second.get_server_metadata()["session"]
    envs, references = (FakeLibero(2), FakeLibero(3)), [OFTPolicy(oft_checkpoint, setting="libero") for _ in range(2)]
    for query in range(3):  # interleaved: neither sees the other's tokens or steps
        for client, env, reference in zip((first, second), envs, references):
            sent, answers = libero_episode(client, env, max_steps=5)
            np.testing.assert_array_equal(answers[0]["actions"], oft_reference(reference, sent[0]))
            assert answers[0]["ttf"]["step"] == query
    first._ws.close()
    second._ws.close()


@pytest.fixture(scope="module")
def keyed_ws(oft_checkpoint):
    with serve_in_thread(create_app(oft_checkpoint, "off", unnorm_key=KEY, api_key="s3cret")) as url:
        yield url


def test_with_an_api_key_the_websocket_wants_openpis_header_before_any_work(keyed_ws):
    port = port_of(keyed_ws)
    for key in (None, "wrong", "s3cre"):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            client_policy.WebsocketClientPolicy("127.0.0.1", port, api_key=key)
        assert refused.value.response.status_code == 401
        assert b"Authorization: Api-Key <key>" in refused.value.response.body
    bearer = {"Authorization": "Bearer s3cret"}
    assert get(keyed_ws, "/sessions", bearer)[1]["sessions"] == []  # no session was made for them
    client = client_policy.WebsocketClientPolicy("127.0.0.1", port, api_key="s3cret")
    assert client.get_server_metadata()["family"] == "OpenVLA-OFT"
    client._ws.close()
    # This server's own scheme works too; a web page (it sends Origin) is refused whatever its key.
    with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", additional_headers={"Authorization": "Bearer s3cret"}) as ws:
        assert unpackb(ws.recv(timeout=10))["chunk_size"] == 8
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        websockets.sync.client.connect(f"ws://127.0.0.1:{port}", origin="http://page.example",
                                       additional_headers={"Authorization": "Api-Key s3cret"})
    assert refused.value.response.status_code == 403 and b"from web pages are refused" in refused.value.response.body
    assert get(keyed_ws, "/healthz") == (200, {"status": "ok"})  # openpi's probe needs no key, as /health
    assert get(keyed_ws, "/sessions")[0] == 401


def connect(url: str):
    ws = websockets.sync.client.connect(f"ws://127.0.0.1:{port_of(url)}", compression=None, max_size=None)
    meta = unpackb(ws.recv(timeout=10))
    return ws, meta["session"]


def closed_with(ws) -> int:
    with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
        ws.recv(timeout=10)
    return closed.value.rcvd.code


def good_element() -> dict:
    image, wrist, state = FakeLibero(0).observe()
    return {"observation/image": image, "observation/wrist_image": wrist, "observation/state": state, "prompt": PROMPT}


@pytest.mark.parametrize("change, error", [
    (lambda e: e.update({"observation/image": e["observation/image"].astype(np.int8)}),
     '"observation/image" must have dtype uint8 (0-255), got int8'),
    (lambda e: e.update({"observation/wrist_image": e["observation/wrist_image"][..., :2]}),
     '"observation/wrist_image" must have shape [H, W, 3] (RGB), got [224, 224, 2]'),
    (lambda e: e.pop("observation/state"), '"observation/state" is missing: this OpenVLA-OFT checkpoint reads a 8-d proprio'),
    (lambda e: e.update({"observation/state": np.zeros(7)}), "got shape [7]"),
    (lambda e: e.update({"observation/state": np.full(8, np.nan)}), "(finite)"),
    (lambda e: e.update({"prompt": ""}), '"prompt" must be a non-empty string'),
    (lambda e: e.update({"prompt": "x" * 5000}), '"prompt" is too long: 5000 characters, at most 2048'),
    (lambda e: e.update({"observation/exterior_image_1_left": e["observation/image"][:8]}),
     "'observation/exterior_image_1_left': not read by this server's OpenVLA-OFT checkpoint (an input it lacks)"),
    (lambda e: e.update({"unnorm_key": "bridge_orig"}), "unknown unnorm_key 'bridge_orig'"),
])
def test_a_bad_observation_gets_a_text_frame_saying_why_then_the_connection_closes(oft_ws, change, error):
    element = good_element()
    change(element)
    client = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(oft_ws))
    session = client.get_server_metadata()["session"]
    with pytest.raises(RuntimeError, match="Error in inference server") as refused:  # openpi's client raises the text
        client.infer(element)
    assert error in str(refused.value)
    assert closed_with(client._ws) == 1008
    assert gone(oft_ws, session)  # its session went with it


def test_malformed_frames_get_a_text_error_and_a_close_code(oft_ws):
    ws, _ = connect(oft_ws)
    ws.send(b"\xc1")
    assert "not valid msgpack-numpy" in ws.recv(timeout=10)
    assert closed_with(ws) == 1008
    ws, _ = connect(oft_ws)
    ws.send(packb([1, 2]))
    assert "a message is a map of observation keys (a dict), got a msgpack list" in ws.recv(timeout=10)
    assert closed_with(ws) == 1008
    ws, _ = connect(oft_ws)
    ws.send(json.dumps({"prompt": PROMPT}))  # a text frame
    assert "this server reads binary frames" in ws.recv(timeout=10)
    assert closed_with(ws) == 1003
    ws, _ = connect(oft_ws)
    ws.send(packb({"observation/image": np.zeros((400, 400, 3), np.uint8)}))  # 480 kB, over the 400 kB limit
    assert "exceeds the limit of 400000 bytes" in ws.recv(timeout=10)
    assert closed_with(ws) == 1009
    ws, _ = connect(oft_ws)
    ws.send(bytes(900_000))  # past twice the limit: the protocol itself stops it
    assert closed_with(ws) == 1009


def test_an_openvla_checkpoint_over_the_websocket(tiny_checkpoint, moving_frames):
    """Single camera, no proprio, a chunk of one: read from what the policy declares."""
    with serve_in_thread(create_app(tiny_checkpoint, "real-robot")) as url:
        client = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(url))
        meta = client.get_server_metadata()
        assert (meta["cameras"], meta["proprio_dim"], meta["chunk_size"], meta["action_dim"]) == (["primary"], 0, 1, 7)
        assert meta["image_keys"] == {"primary": "observation/image"} and "observation/state" not in meta["observation_keys"]
        reference = OpenVLAPolicy(tiny_checkpoint, setting="real-robot")
        for i, frame in enumerate(moving_frames[:4]):
            answer = client.infer({"observation/image": frame, "prompt": "pick up the ketchup", "unnorm_key": KEY})
            assert answer["actions"].shape == (1, 7)
            np.testing.assert_array_equal(answer["actions"][0], reference.act(frame, "pick up the ketchup", KEY))
            assert answer["ttf"]["keyframe"] == reference.last.is_keyframe and answer["ttf"]["step"] == i
        # openpi's LIBERO client sends a wrist image and a state: refused, as the HTTP route refuses them here.
        with pytest.raises(RuntimeError) as refused:
            client.infer({"observation/image": moving_frames[0], "observation/wrist_image": moving_frames[1],
                          "observation/state": np.zeros(8), "prompt": "pick", "unnorm_key": KEY})
        assert ("'observation/wrist_image', 'observation/state': not read by this server's OpenVLA checkpoint (an input "
                "it lacks); it reads 'observation/image' (camera primary)") in str(refused.value)
        # The statistics key: this checkpoint has several and the server names none.
        client = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(url))
        with pytest.raises(RuntimeError, match="statistics for several datasets; pass unnorm_key"):
            client.infer({"observation/image": moving_frames[0], "prompt": "pick"})


def test_connections_hold_their_sessions_until_they_close_or_fall_silent(oft_checkpoint):
    app = create_app(oft_checkpoint, "off", unnorm_key=KEY, max_sessions=1, session_timeout_s=1.0)
    with serve_in_thread(app) as url:
        started = time.monotonic()  # before the server's wait for a first message begins
        ws, session = connect(url)
        # The table is full and an open connection is never evicted: the next one is refused before it opens.
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            connect(url)
        assert refused.value.response.status_code == 503 and b"open websocket connection" in refused.value.response.body
        assert "no message for 1 s (the server's session timeout)" in ws.recv(timeout=10)
        assert closed_with(ws) == 1000 and 1.0 <= time.monotonic() - started < 10
        assert gone(url, session)
        ws, session = connect(url)  # room again
        assert session in get(url, "/sessions")[1]["sessions"]
        ws.close()


def test_a_connection_batches_with_http_robots_and_keeps_its_own_chunks(oft_checkpoint):
    """The websocket goes through the HTTP route's batcher: asking together, a connection and an HTTP session
    share one forward, each with its own TTF state (OFT: within 1e-5 in fp32, as between HTTP sessions)."""
    import threading

    from ttf_vla.serving import jsonnumpy

    app = create_app(oft_checkpoint, "libero", unnorm_key=KEY, batch_window_ms=300.0, max_batch=4)
    own = {"ws": OFTPolicy(oft_checkpoint, setting="libero"), "http": OFTPolicy(oft_checkpoint, setting="libero")}
    envs, rounds = {"ws": FakeLibero(4), "http": FakeLibero(5)}, []
    with serve_in_thread(app) as url:
        client = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(url))
        # Back to back (the references after): the batcher waits for others only while they asked within a second.
        for _ in range(3):
            elements, results = {}, {}
            for name, env in envs.items():
                env.step([0.0] * 7)
                image, wrist, state = env.observe()
                elements[name] = {"observation/image": image, "observation/wrist_image": wrist, "observation/state": state,
                                  "prompt": PROMPT}
            barrier = threading.Barrier(2)

            def over_ws():
                barrier.wait()
                answer = client.infer(elements["ws"])
                results["ws"] = (answer["actions"], answer["ttf"]["batch"])

            def over_http():
                element = elements["http"]
                body = jsonnumpy.dumps({"full_image": element["observation/image"], "session": "http-robot",
                                        "wrist_image": element["observation/wrist_image"], "instruction": PROMPT,
                                        "state": element["observation/state"]}).encode()
                request = urllib.request.Request(url + "/act", data=body, headers={"Content-Type": "application/json"})
                barrier.wait()
                with _OPENER.open(request, timeout=30) as response:
                    results["http"] = (np.stack(jsonnumpy.loads(response.read())), int(response.headers["X-TTF-Batch"]))

            threads = [threading.Thread(target=over_ws), threading.Thread(target=over_http)]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(60)
            assert set(results) == {"ws", "http"}  # each answered
            rounds.append((elements, results))
        client._ws.close()
        batching = get(url, "/health")[1]["batching"]
    for elements, results in rounds:
        for name, (actions, _) in results.items():
            np.testing.assert_allclose(actions, oft_reference(own[name], elements[name]), atol=1e-5, rtol=0)
    assert max(batch for _, results in rounds for _, batch in results.values()) == 2
    assert batching["queries"] == 6 and batching["forwards"] < 6


def test_a_failing_model_gets_a_text_frame_and_a_1011_close(oft_checkpoint):
    app = create_app(oft_checkpoint, "off", unnorm_key=KEY)
    with serve_in_thread(app) as url:
        client = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(url))
        session = client.get_server_metadata()["session"]

        def broken(observation):
            raise RuntimeError("boom")

        app.state.registry.sessions[session].policy.infer = broken  # what the batcher runs for a lone query
        with pytest.raises(RuntimeError) as failed:
            client.infer(good_element())
        assert "the policy failed: RuntimeError: boom; the connection closes, and its session with it" in str(failed.value)
        assert closed_with(client._ws) == 1011
        assert gone(url, session)


# --------------------------------------------------------------------------------------------- pi0


class RenderedLibero:
    """A stand-in for the LIBERO env of openpi's main.py: 256 x 256 renders of both cameras, upside down as LIBERO
    renders them, and the robot's eef pose and fingers, all moved by the executed actions."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self.x, self.executed = 30, []

    def obs(self) -> dict:
        agentview = np.full((256, 256, 3), 80, np.uint8)
        agentview[90:140, self.x : self.x + 40] = (210, 50, 40)
        quat = self.rng.normal(size=4)
        return {"agentview_image": agentview, "robot0_eye_in_hand_image": np.roll(agentview, 70, axis=1) // 2 + 40,
                "robot0_eef_pos": np.array([self.x / 256.0, 0.05, 0.9]), "robot0_eef_quat": quat / np.linalg.norm(quat),
                "robot0_gripper_qpos": self.rng.normal(0, 0.02, 2)}

    def step(self, action: list) -> dict:
        assert len(action) == 7 and all(isinstance(a, float) for a in action)
        self.executed.append(action)
        self.x = (self.x + 5) % 200
        return self.obs()


def main_py_episode(client, env: RenderedLibero, max_steps: int, replan_steps: int = 5) -> tuple[list, list, list]:
    """examples/libero/main.py's loop after its wait steps, as written there (its image_tools, its state). Returns
    the raw observations of each query, the elements sent and the answers."""
    from openpi_client import image_tools

    from ttf_vla.envs.libero import quat_to_axis_angle  # the same values as main.py's _quat2axisangle (tests/envs)

    action_plan, raw, sent, answers = collections.deque(), [], [], []
    obs = env.obs()
    for _ in range(max_steps):
        img = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
        wrist_img = np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1])
        img = image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224))
        wrist_img = image_tools.convert_to_uint8(image_tools.resize_with_pad(wrist_img, 224, 224))
        if not action_plan:
            element = {"observation/image": img, "observation/wrist_image": wrist_img,
                       "observation/state": np.concatenate((obs["robot0_eef_pos"], quat_to_axis_angle(obs["robot0_eef_quat"]),
                                                            obs["robot0_gripper_qpos"])),
                       "prompt": PROMPT}
            answer = client.infer(element)
            action_chunk = answer["actions"]
            assert len(action_chunk) >= replan_steps
            action_plan.extend(action_chunk[:replan_steps])
            raw.append(obs)
            sent.append(element)
            answers.append(answer)
        obs = env.step(action_plan.popleft().tolist())
    return raw, sent, answers


class EnvView:
    """`eval libero`'s view of one raw observation: the env methods its protocol reads."""

    def __init__(self, obs: dict):
        self.obs = obs

    def frame(self, obs):
        return obs["agentview_image"]

    def wrist_frame(self, obs):
        return obs["robot0_eye_in_hand_image"]

    def proprio(self, obs, dtype=np.float32):
        from ttf_vla.envs.libero import proprio

        return proprio(obs, dtype)


@pytest.fixture(scope="module")
def pi0_checkpoint():
    from ttf_vla.models.pi0 import random_pi0_checkpoint

    return random_pi0_checkpoint("tiny", seed=0)


def test_openpis_client_drives_a_pi0_through_main_pys_loop_and_gets_its_own_chunks(pi0_checkpoint):
    """The answers equal the policy's own `infer` on what `eval libero`'s openpi protocol makes of the same renders:
    the client's images and state are the protocol's, bit for bit."""
    from ttf_vla.envs.protocols import OPENPI
    from ttf_vla.policies import Pi0Policy

    with serve_in_thread(create_app(pi0_checkpoint, "libero")) as url:
        client = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(url))
        meta = client.get_server_metadata()
        assert {k: meta[k] for k in ("family", "cameras", "proprio_dim", "action_dim", "chunk_size", "execute",
                                     "unnorm_keys", "default_unnorm_key")} == {
            "family": "pi0", "cameras": ["primary", "wrist"], "proprio_dim": 8, "action_dim": 7, "chunk_size": 50,
            "execute": 5, "unnorm_keys": None, "default_unnorm_key": None}
        env = RenderedLibero(0)
        raw, sent, answers = main_py_episode(client, env, max_steps=12)  # 3 queries: 5 + 5 + 2
        assert len(answers) == 3 and len(env.executed) == 12
        reference = Pi0Policy(pi0_checkpoint, setting="libero")
        for i, (obs, element, answer) in enumerate(zip(raw, sent, answers)):
            view = EnvView(obs)
            images = {camera: OPENPI.prepare(getattr(view, OPENPI.frame_method(camera))(obs), center_crop=False)
                      for camera in ("primary", "wrist")}
            np.testing.assert_array_equal(images["primary"], element["observation/image"])
            np.testing.assert_array_equal(images["wrist"], element["observation/wrist_image"])
            state = OPENPI.read_proprio(view, obs)
            np.testing.assert_array_equal(state, element["observation/state"])
            assert answer["actions"].shape == (50, 7)
            np.testing.assert_array_equal(answer["actions"], reference.infer(Observation(images, PROMPT, state)),
                                          err_msg=f"query {i}")
            assert answer["ttf"]["step"] == i and answer["ttf"]["keyframe"] == (i % 3 == 0)
        # openpi's loop steps the first 5 of each chunk as they came.
        np.testing.assert_array_equal(np.array(env.executed[:5]), answers[0]["actions"][:5])

        # pi0 carries one set of statistics: a key is refused, saying so.
        client = client_policy.WebsocketClientPolicy("127.0.0.1", port_of(url))
        with pytest.raises(RuntimeError) as refused:
            client.infer({**sent[0], "unnorm_key": KEY})
        assert (f'"unnorm_key" {KEY!r}: this pi0 checkpoint carries one set of statistics, not one per dataset; '
                "send no unnorm_key") in str(refused.value)
        assert get(url, "/health")[1]["unnorm_keys"] is None


def test_a_pi0_server_refuses_a_default_unnorm_key(pi0_checkpoint):
    with pytest.raises(ValueError, match="--unnorm-key 'libero_object_no_noops': this pi0 checkpoint carries one set "
                                         "of statistics, not one per dataset, so there is no key to choose; leave it out"):
        create_app(pi0_checkpoint, "off", unnorm_key=KEY)
