"""The policy server over real HTTP on 127.0.0.1, with the tiny checkpoint."""

from __future__ import annotations

import base64
import json
import re
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from ttf_vla.policies import OpenVLAPolicy  # noqa: E402
from ttf_vla.serving import jsonnumpy  # noqa: E402
from ttf_vla.serving.server import create_app, serve_in_thread  # noqa: E402

KEY = "libero_object_no_noops"
TTF = "real-robot"
MAX_BODY = 1_000_000
_OPENER = urllib.request.build_opener(urllib.request.ProxyHandler({}))


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    app = create_app(tiny_checkpoint, TTF, max_body_bytes=MAX_BODY)
    with serve_in_thread(app) as url:
        yield url, app


def http(url: str, path: str, body: bytes | None = None, method: str | None = None) -> tuple[int, bytes, dict]:
    request = urllib.request.Request(url + path, data=body, method=method or ("POST" if body is not None else "GET"))
    request.add_header("Content-Type", "application/json")
    try:
        with _OPENER.open(request, timeout=30) as response:
            return response.status, response.read(), {k.lower(): v for k, v in response.headers.items()}
    except urllib.error.HTTPError as error:
        return error.code, error.read(), {k.lower(): v for k, v in error.headers.items()}


def act(url: str, image, instruction: str, session: str | None = None, unnorm_key: str | None = KEY, **extra):
    payload = {"image": image, "instruction": instruction, **extra}
    if unnorm_key is not None:
        payload["unnorm_key"] = unnorm_key
    if session is not None:
        payload["session"] = session
    status, body, _ = http(url, "/act", jsonnumpy.dumps(payload).encode())
    assert status == 200, body
    return jsonnumpy.loads(body)


def info(url: str, session: str) -> dict:
    status, body, _ = http(url, f"/sessions/{session}")
    assert status == 200, body
    return json.loads(body)


def record(step_json: dict) -> dict:
    """A step record without its timing and batch (a batch's FLOPs are shared out, its padding included)."""
    return {k: v for k, v in step_json.items() if k not in ("ms", "batch", "flops")}


def reference(checkpoint, frames, instruction: str) -> list[tuple[np.ndarray, dict]]:
    """What one policy alone does on this frame sequence: (action, step record without timing) per step."""
    policy = OpenVLAPolicy(checkpoint, setting=TTF)
    out = []
    for frame in frames:
        action = policy.act(frame, instruction, KEY)
        out.append((action, record(policy.last.to_json())))
    return out


def test_openvla_client_format_gets_a_7d_action(server):
    """A client written against OpenVLA's deploy.py docs: json_numpy-encoded payload, plain and `encoded`."""
    json_numpy = pytest.importorskip("json_numpy")
    url, _ = server
    image = np.zeros((256, 256, 3), dtype=np.uint8)
    payload = {"image": image, "instruction": "do something", "unnorm_key": KEY, "session": "openvla-format"}
    status, body, headers = http(url, "/act", json_numpy.dumps(payload).encode())
    assert status == 200 and headers["content-type"] == "application/json"
    action = json_numpy.loads(body)
    assert isinstance(action, np.ndarray) and action.shape == (7,) and action.dtype == np.float64
    assert headers["x-ttf-session"] == "openvla-format" and headers["x-ttf-step"] == "0" and headers["x-ttf-keyframe"] == "1"

    encoded = json.dumps({"encoded": json_numpy.dumps(payload)}).encode()
    status, body, headers = http(url, "/act", encoded)
    assert status == 200
    answer = json.loads(body)
    assert isinstance(answer, str)  # OpenVLA answers the encoded form with a json-numpy string
    np.testing.assert_array_equal(json_numpy.loads(answer), action)
    assert headers["x-ttf-step"] == "1"


def test_requests_without_session_share_the_default_session(server, moving_frames):
    url, _ = server
    act(url, moving_frames[0], "go default")
    act(url, moving_frames[1], "go default")
    state = info(url, "default")
    assert state["session"] == "default" and state["step"] == 2 and state["instruction"] == "go default"


def test_interleaved_sessions_match_each_session_alone(server, tiny_checkpoint, moving_frames):
    url, _ = server
    frames_a, frames_b = moving_frames[:4], moving_frames[::-1][:4]
    ref_a = reference(tiny_checkpoint, frames_a, "pick up the ketchup")
    ref_b = reference(tiny_checkpoint, frames_b, "open the drawer")
    # Sanity: one shared state would show (the step records differ), so the test can see a leak.
    shared = OpenVLAPolicy(tiny_checkpoint, setting=TTF)
    leaked = []
    for fa, fb in zip(frames_a, frames_b):
        shared.act(fa, "pick up the ketchup", KEY)
        leaked.append(record(shared.last.to_json()))
        shared.act(fb, "open the drawer", KEY)
    assert leaked != [r for _, r in ref_a]

    for i in range(4):
        for session, frames, instruction, ref in (("a", frames_a, "pick up the ketchup", ref_a), ("b", frames_b, "open the drawer", ref_b)):
            action = act(url, frames[i], instruction, session=f"interleaved-{session}")
            np.testing.assert_array_equal(action, ref[i][0])
            assert record(info(url, f"interleaved-{session}")["last"]) == ref[i][1]


def test_concurrent_sessions_match_each_session_alone(server, tiny_checkpoint, moving_frames):
    url, _ = server
    jobs = {"cc-a": (moving_frames[:3], "pick up the ketchup"), "cc-b": (moving_frames[3:6], "open the drawer")}
    results: dict[str, list] = {}

    def run(session, frames, instruction):
        results[session] = [(act(url, f, instruction, session=session), record(info(url, session)["last"])) for f in frames]

    threads = [threading.Thread(target=run, args=(s, *job)) for s, job in jobs.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for session, (frames, instruction) in jobs.items():
        ref = reference(tiny_checkpoint, frames, instruction)
        assert len(results[session]) == len(ref)
        for (action, rec), (ref_action, ref_rec) in zip(results[session], ref):
            np.testing.assert_array_equal(action, ref_action)
            assert rec == ref_rec


def test_reset_and_new_instruction_start_an_episode(server, moving_frames):
    url, _ = server
    s = "reset-me"
    for frame in moving_frames[:2]:
        act(url, frame, "pick up the ketchup", session=s)
    state = info(url, s)
    assert state["step"] == 2 and state["last"]["keyframe"] is False and state["stats"]["keyframes"] == 1

    status, body, _ = http(url, "/reset", json.dumps({"session": s}).encode())
    assert status == 200 and json.loads(body) == {"session": s, "episode": 1, "step": 0}
    state = info(url, s)
    assert state["step"] == 0 and state["last"] is None and state["stats"]["queries"] == 0

    act(url, moving_frames[2], "pick up the ketchup", session=s)
    state = info(url, s)
    assert state["last"]["keyframe"] is True and state["last"]["step"] == 0
    assert state["stats"] == {**state["stats"], "queries": 1, "keyframes": 1, "reused_slots": 0}
    assert state["episode"] == 1 and state["steps_total"] == 3

    act(url, moving_frames[3], "pick up the ketchup", session=s)
    act(url, moving_frames[4], "open the drawer", session=s)  # a new instruction: a new episode
    state = info(url, s)
    assert state["episode"] == 2 and state["step"] == 1 and state["last"]["keyframe"] is True
    assert state["instruction"] == "open the drawer"


def _raw_image(array: np.ndarray) -> dict:
    return jsonnumpy.encode_array(array)


def _bad_requests(image: np.ndarray, session: str) -> list[tuple[str, bytes, int, str]]:
    def body(**payload) -> bytes:
        return json.dumps({"instruction": "a different instruction", "unnorm_key": KEY, "session": session, **payload}).encode()

    good = _raw_image(image)
    short = {**good, "__numpy__": base64.b64encode(b"\x00" * 10).decode()}
    big = np.zeros((700, 700, 3), dtype=np.uint8)  # about 2 MB of base64: over the 1 MB limit
    return [
        ("not an image", body(image="a cat"), 400, "not an image array"),
        ("a nested list", body(image=image[:2, :2].tolist()), 400, "JSON array"),
        ("no image", body(), 400, '"image" is missing'),
        ("grey HxW", body(image=_raw_image(image[..., 0])), 400, "shape [H, W, 3]"),
        ("RGBA", body(image=_raw_image(np.zeros((8, 8, 4), np.uint8))), 400, "got [8, 8, 4]"),
        ("float image", body(image=_raw_image(image.astype(np.float32) / 255)), 400, "dtype uint8 (0-255), got float32"),
        ("bad base64", body(image={**good, "__numpy__": "!!not base64!!"}), 400, "not valid base64"),
        ("short data", body(image=short), 400, "holds 10 bytes"),
        ("object dtype", body(image={**good, "dtype": "O"}), 400, "not allowed"),
        ("unknown unnorm_key", body(image=good, unnorm_key="bridge_orig"), 400, "libero_object_no_noops"),
        ("oversized", body(image=_raw_image(big)), 413, f"limit of {MAX_BODY} bytes"),
        ("not JSON", b"{image: nope", 400, "not valid JSON"),
        ("a JSON list", b"[1, 2]", 400, "must be a JSON object"),
        ("no instruction", body(image=good, instruction=""), 400, '"instruction" must be a non-empty string'),
        ("endless instruction", body(image=good, instruction="pick it up " * 2000), 400, '"instruction" is too long'),
        ("bad session id", body(image=good, session="a b/c"), 400, '"session" must be'),
        ("encoded + extra keys", json.dumps({"encoded": "{}", "session": session}).encode(), 400, "the encoded form"),
        ("encoded not a payload", json.dumps({"encoded": "[1]"}).encode(), 400, '"encoded" must be a JSON object'),
    ]


def test_bad_input_is_refused_with_a_message_and_leaves_the_session_intact(server, tiny_checkpoint, moving_frames):
    url, _ = server
    s = "victim"
    frames = moving_frames[:3]
    ref = reference(tiny_checkpoint, frames, "pick up the ketchup")
    for frame in frames[:2]:
        act(url, frame, "pick up the ketchup", session=s)
    before = info(url, s)

    for name, body, status, message in _bad_requests(frames[2], s):
        got, answer, _ = http(url, "/act", body)
        assert got == status, (name, answer)
        error = json.loads(answer)["error"]
        assert message in error, (name, error)
        after = info(url, s)
        assert (after["step"], after["steps_total"], after["episode"], after["instruction"]) == (2, 2, 0, "pick up the ketchup"), name
        assert after["last"] == before["last"] and after["stats"] == before["stats"], name

    unknown_key = {name: body for name, body, _, _ in _bad_requests(frames[2], s)}["unknown unnorm_key"]
    got, answer, _ = http(url, "/act", unknown_key)
    assert json.loads(answer)["unnorm_keys"] == sorted(tiny_checkpoint.norm_stats)
    got, answer, _ = http(url, "/sessions/nobody-here")
    assert got == 404 and "unknown session 'nobody-here'" in json.loads(answer)["error"]
    got, answer, _ = http(url, "/reset", b"{not json")
    assert got == 400 and info(url, s)["step"] == 2  # a broken reset does not reset

    # The next valid request continues the episode exactly where it was.
    action = act(url, frames[2], "pick up the ketchup", session=s)
    np.testing.assert_array_equal(action, ref[2][0])
    state = info(url, s)
    assert state["step"] == 3 and record(state["last"]) == ref[2][1]
    assert http(url, "/health")[0] == 200


def test_failure_inside_the_model_answers_500_and_resets_the_session(server, moving_frames):
    url, app = server
    s = "crashy"
    act(url, moving_frames[0], "pick up", session=s)
    policy = app.state.registry.sessions[s].policy

    def broken(*args, **kwargs):
        raise RuntimeError("simulated CUDA error")

    policy.act = broken
    status, body, _ = http(url, "/act", jsonnumpy.dumps({"image": moving_frames[1], "instruction": "pick up", "unnorm_key": KEY, "session": s}).encode())
    assert status == 500 and "simulated CUDA error" in json.loads(body)["error"]
    del policy.act
    assert info(url, s)["step"] == 0
    act(url, moving_frames[1], "pick up", session=s)
    assert info(url, s)["last"]["keyframe"] is True


def test_health_and_session_list(server, tiny_checkpoint):
    url, _ = server
    status, body, _ = http(url, "/health")
    health = json.loads(body)
    assert status == 200 and health["status"] == "ok"
    assert health["ttf"]["tau"] == 0.01 and health["ttf"]["topk"] == 100
    assert health["unnorm_keys"] == sorted(tiny_checkpoint.norm_stats)
    assert http(url, "/sessions")[0] == 200


def test_idle_sessions_are_dropped(tiny_checkpoint, moving_frames):
    app = create_app(tiny_checkpoint, "off", session_timeout_s=0.3)
    with serve_in_thread(app) as url:
        act(url, moving_frames[0], "pick up", session="sleepy")
        assert info(url, "sleepy")["step"] == 1
        time.sleep(0.5)
        status, body, _ = http(url, "/sessions/sleepy")
        assert status == 404 and "dropped after 0.3 s idle" in json.loads(body)["error"]
        assert json.loads(http(url, "/health")[1])["sessions"] == 0
        act(url, moving_frames[1], "pick up", session="sleepy")  # comes back as a new episode
        assert info(url, "sleepy")["step"] == 1


def test_framework_errors_use_the_servers_error_format(server):
    url, _ = server
    status, body, _ = http(url, "/nowhere")
    assert status == 404 and "no route /nowhere; routes: POST /act" in json.loads(body)["error"]
    status, body, _ = http(url, "/act", method="GET")
    assert status == 405 and json.loads(body) == {"error": "GET is not allowed on /act"}


def test_an_api_key_guards_every_route_but_health(tiny_checkpoint, moving_frames, monkeypatch):
    from ttf_vla.serving.client import PolicyClient, PolicyServerError

    app = create_app(tiny_checkpoint, "off", api_key="s3cret")
    with serve_in_thread(app) as url:
        assert http(url, "/health")[0] == 200
        payload = jsonnumpy.dumps({"image": moving_frames[0], "instruction": "pick up", "unnorm_key": KEY}).encode()
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"}, {"Authorization": "Basic s3cret"}):
            request = urllib.request.Request(url + "/act", data=payload, headers={"Content-Type": "application/json", **headers})
            with pytest.raises(urllib.error.HTTPError) as refused:
                _OPENER.open(request, timeout=30)
            assert refused.value.code == 401 and "Authorization: Bearer <key>" in json.loads(refused.value.read())["error"]
        for path in ("/sessions", "/sessions/default", "/nowhere"):
            assert http(url, path)[0] == 401
        with pytest.raises(PolicyServerError, match="401"):
            PolicyClient(url).act(moving_frames[0], "pick up", KEY)
        assert PolicyClient(url, api_key="s3cret").act(moving_frames[0], "pick up", KEY).shape == (7,)
        monkeypatch.setenv("TTF_VLA_API_KEY", "s3cret")
        assert PolicyClient(url, session="env").act(moving_frames[0], "pick up", KEY).shape == (7,)
    with pytest.raises(ValueError, match="non-empty"):
        create_app(tiny_checkpoint, "off", api_key="")


def test_a_full_session_table_evicts_the_least_recently_used_idle_session(tiny_checkpoint, moving_frames):
    app = create_app(tiny_checkpoint, "off", max_sessions=3)
    with serve_in_thread(app) as url:
        for name in ("a", "b", "c"):
            act(url, moving_frames[0], "pick up", session=name)
        act(url, moving_frames[1], "pick up", session="a")  # a is now the most recently used
        for throwaway in range(10):  # a flood of throw-away ids never locks a robot out
            act(url, moving_frames[0], "pick up", session=f"junk-{throwaway}")
        assert len(app.state.registry.sessions) == 3
        act(url, moving_frames[0], "pick up", session="robot")
        assert "robot" in app.state.registry.sessions
    registry = app.state.registry
    for session in registry.sessions.values():
        session.pending = 1  # every session busy: nothing may be evicted
    with pytest.raises(Exception, match="all 3 sessions have a request in flight"):
        registry.get("late", create=True)


def test_a_15_mb_instruction_does_not_delay_another_session(tiny_checkpoint, moving_frames):
    app = create_app(tiny_checkpoint, "off")  # the default 16 MiB body limit: the instruction gets through to parsing
    with serve_in_thread(app) as url:
        act(url, moving_frames[0], "pick up", session="steady")
        start = time.monotonic()
        act(url, moving_frames[1], "pick up", session="steady")
        alone = time.monotonic() - start
        huge = jsonnumpy.dumps({"image": moving_frames[0], "instruction": "x" * (15 * 1024 * 1024), "session": "flood"}).encode()
        answers = []
        flood = threading.Thread(target=lambda: answers.append(http(url, "/act", huge)))
        flood.start()
        time.sleep(0.05)  # the flood is being sent or parsed
        start = time.monotonic()
        act(url, moving_frames[2], "pick up", session="steady")
        during = time.monotonic() - start
        flood.join(60)
        status, body, _ = answers[0]
        assert status == 400 and "15728640 characters, at most 2048" in json.loads(body)["error"]
        assert during < alone + 1.0, (during, alone)
        assert "flood" not in app.state.registry.sessions


def test_serve_refuses_an_open_host_without_a_key_and_defaults_to_the_embedded_model(monkeypatch, capsys):
    from ttf_vla.cli import main
    from ttf_vla.models.defaults import default_checkpoint
    from ttf_vla.serving import server as server_module

    assert main(["serve", "--host", "0.0.0.0"]) == 2
    assert "without authentication" in capsys.readouterr().err
    served = {}
    monkeypatch.setattr(server_module, "serve", lambda checkpoint, **options: served.update(path=checkpoint.path, **options))
    assert main(["serve", "--host", "0.0.0.0", "--api-key", "k", "--port", "0"]) == 0
    assert Path(served["path"]).resolve() == default_checkpoint().resolve() and served["api_key"] == "k"
    monkeypatch.setenv("TTF_VLA_API_KEY", "from-env")
    assert main(["serve", "--host", "10.0.0.5"]) == 0 and served["api_key"] == "from-env"
    monkeypatch.delenv("TTF_VLA_API_KEY")
    assert main(["serve", "--host", "::1"]) == 0 and served["api_key"] is None  # loopback: no key needed


def _at_once(url: str, requests: dict[str, tuple]) -> dict[str, tuple[int, bytes, dict]]:
    """POST /act (image, instruction) for every session at the same moment; {session: (status, body, headers)}."""
    return _payloads_at_once(url, {s: {"image": image, "instruction": text, "unnorm_key": KEY, "session": s}
                                   for s, (image, text) in requests.items()})


def _payloads_at_once(url: str, payloads: dict[str, dict]) -> dict[str, tuple[int, bytes, dict]]:
    answers, start = {}, threading.Barrier(len(payloads))

    def send(session, payload):
        body = jsonnumpy.dumps(payload).encode()
        start.wait()
        answers[session] = http(url, "/act", body)

    threads = [threading.Thread(target=send, args=item) for item in payloads.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    return answers


def test_sessions_that_ask_together_share_one_forward_and_get_their_own_answers(tiny_checkpoint, moving_frames):
    jobs = {f"batch-{i}": (moving_frames[i : i + 3], text) for i, text in enumerate(["pick up the ketchup", "open the drawer", "go", "stack the bowls"])}
    app = create_app(tiny_checkpoint, TTF, batch_window_ms=300.0, max_batch=4)
    sizes = []
    with serve_in_thread(app) as url:
        for step in range(3):
            answers = _at_once(url, {s: (frames[step], text) for s, (frames, text) in jobs.items()})
            for session, (frames, text) in jobs.items():
                status, body, headers = answers[session]
                assert status == 200, body
                sizes.append(int(headers["x-ttf-batch"]))
                action, ref_record = reference(tiny_checkpoint, frames[: step + 1], text)[step]
                np.testing.assert_array_equal(jsonnumpy.loads(body), action)
                assert record(info(url, session)["last"]) == ref_record
        batching = json.loads(http(url, "/health")[1])["batching"]
    assert max(sizes) > 1 and batching["largest_batch"] == max(sizes) <= 4
    assert batching["queries"] == 12 and batching["forwards"] < 12


def test_a_failing_query_fails_alone_and_its_batch_still_answers(tiny_checkpoint, moving_frames):
    app = create_app(tiny_checkpoint, TTF, batch_window_ms=300.0)
    with serve_in_thread(app) as url:
        for session in ("good", "bad"):
            act(url, moving_frames[0], "pick up", session=session)
        bad = app.state.registry.sessions["bad"].policy

        def broken(*args, **kwargs):
            raise RuntimeError("simulated bad frame")

        bad._prepare = broken  # fails inside the batch (and again when it runs alone)
        answers = _at_once(url, {"good": (moving_frames[1], "pick up"), "bad": (moving_frames[1], "pick up")})
        assert answers["good"][0] == 200 and answers["bad"][0] == 500
        assert "simulated bad frame" in json.loads(answers["bad"][1])["error"]
        assert info(url, "good")["step"] == 2 and info(url, "good")["last"]["keyframe"] is False
        assert json.loads(http(url, "/health")[1])["batching"]["fallbacks"] == 1


def test_max_batch_1_runs_one_query_per_forward(tiny_checkpoint, moving_frames):
    app = create_app(tiny_checkpoint, TTF, batch_window_ms=300.0, max_batch=1)
    with serve_in_thread(app) as url:
        answers = _at_once(url, {"one": (moving_frames[0], "go"), "two": (moving_frames[1], "go")})
        assert {a[2]["x-ttf-batch"] for a in answers.values()} == {"1"}
    with pytest.raises(ValueError, match="max_batch must be an int >= 1"):
        create_app(tiny_checkpoint, TTF, max_batch=0)


def test_a_lone_session_does_not_wait_for_the_batch_window(tiny_checkpoint, moving_frames):
    app = create_app(tiny_checkpoint, TTF, batch_window_ms=1000.0)
    with serve_in_thread(app) as url:
        start = time.monotonic()
        for frame in moving_frames[:4]:
            act(url, frame, "go alone", session="lone")
        assert time.monotonic() - start < 3.0  # four waits of the 1 s window would take 4 s


# --------------------------------------------------------------------------- OpenVLA-OFT


@pytest.fixture(scope="module")
def oft_server():
    from ttf_vla.models.oft import random_oft_checkpoint

    checkpoint = random_oft_checkpoint("tiny", seed=0)
    with serve_in_thread(create_app(checkpoint, "off")) as url:
        yield url, checkpoint


@pytest.fixture(scope="module")
def renders():
    """256x256 frames as LIBERO renders them (upside down): the third-person camera's and the wrist's."""
    from ttf_vla.quickstart import moving_object_frames

    frames = moving_object_frames(4, size=256)
    return frames[0], np.roll(frames[3], 40, axis=1)


def test_oft_takes_its_deploy_scripts_fields_and_answers_the_chunk(oft_server, moving_frames):
    from ttf_vla.envs.preprocess import center_crop_resize
    from ttf_vla.policies import OFTPolicy

    url, checkpoint = oft_server
    state = np.linspace(-0.2, 0.3, 8)
    payload = {"full_image": moving_frames[0], "wrist_image": moving_frames[1], "state": state,
               "instruction": "pick up the milk", "unnorm_key": KEY, "session": "oft-a"}
    status, body, headers = http(url, "/act", jsonnumpy.dumps(payload).encode())
    assert status == 200, body
    actions = jsonnumpy.loads(body)
    # 224x224 frames: no JPEG or resize on the server, only OFT deploy's centre crop.
    expected = OFTPolicy(checkpoint).act_chunk(center_crop_resize(moving_frames[0]), center_crop_resize(moving_frames[1]),
                                               state, "pick up the milk", KEY)
    assert isinstance(actions, list) and len(actions) == 8  # OFT's answer form to OFT's field names
    assert all(a.shape == (7,) and a.dtype == np.float64 for a in actions)
    np.testing.assert_array_equal(np.stack(actions), expected)
    assert headers["x-ttf-step"] == "0" and headers["x-ttf-batch"] == "1"
    # OpenVLA's names, and the proprio as a plain JSON list: the same chunk, as one [8, 7] array.
    same = act(url, moving_frames[0], "pick up the milk", session="oft-b", wrist_image=moving_frames[1], proprio=state.tolist())
    assert same.shape == (8, 7)
    np.testing.assert_array_equal(same, expected)
    last = info(url, "oft-a")["last"]
    assert last["step"] == 0 and len(last["chunk"]) == 8


def test_an_oft_client_gets_the_chunk_eval_libero_gives(renders):
    """OFT's own client code path, unchanged: `get_action_from_server` (requests' `json=` and `.json()` under
    `json_numpy.patch()`: json_numpy's dumps and loads) and run_libero_eval's action queue. Its frames are
    uncropped: 256x256 renders rotated upright, or resized to 224 on the client as run_libero_eval's
    `prepare_observation` does. Either way the server must give the chunk of `eval libero`'s preprocessing."""
    from collections import deque

    from ttf_vla.envs.preprocess import preprocess_libero_frame, rotate_180
    from ttf_vla.models.oft import random_oft_checkpoint
    from ttf_vla.policies import OFTPolicy

    json_numpy = pytest.importorskip("json_numpy")
    checkpoint = random_oft_checkpoint("tiny", seed=0)
    render, wrist_render = renders
    state = np.linspace(-0.2, 0.3, 8)
    instruction = "pick up the milk and place it in the basket"
    # What `eval libero` feeds the policy for these renders (OFT: both cameras, centre-cropped).
    evaluated = OFTPolicy(checkpoint).act_chunk(preprocess_libero_frame(render, center_crop=True),
                                                preprocess_libero_frame(wrist_render, center_crop=True), state, instruction, KEY)
    uncropped = OFTPolicy(checkpoint).act_chunk(preprocess_libero_frame(render, center_crop=False),
                                                preprocess_libero_frame(wrist_render, center_crop=False), state, instruction, KEY)
    assert np.abs(evaluated - uncropped).max() > 1e-3  # the crop moves the chunk: a server without it would show

    sent = {"256x256": (rotate_180(render), rotate_180(wrist_render)),
            "224x224": (preprocess_libero_frame(render, False), preprocess_libero_frame(wrist_render, False))}
    app = create_app(checkpoint, "off", unnorm_key=KEY)  # OFT's clients send no key: the server's own, as OFT's
    with serve_in_thread(app) as url:
        preprocessing = json.loads(http(url, "/health")[1])["preprocessing"]
        assert preprocessing["center_crop"] == 0.9 and "Lanczos-3" in preprocessing["steps"][0]
        for size, (image, wrist_image) in sent.items():
            observation = {"full_image": image, "wrist_image": wrist_image, "state": state}
            observation["instruction"] = instruction
            status, body, _ = http(url, "/act", json_numpy.dumps(observation).encode())
            assert status == 200, body
            actions = json_numpy.loads(body)
            action_queue = deque(maxlen=8)
            action_queue.extend(actions[:8])
            executed = [action_queue.popleft().tolist() for _ in range(8)]  # env.step(action.tolist())
            np.testing.assert_array_equal(np.array(executed), evaluated, err_msg=size)
            # On the wire, what OFT's deploy.py answers: JSONResponse(list of arrays) under json_numpy.patch().
            assert json.loads(body) == json.loads(json_numpy.dumps([row for row in evaluated]))
            # The `encoded` form (a client without json_numpy on its side of the request): a json-numpy string.
            status, body, _ = http(url, "/act", json.dumps({"encoded": json_numpy.dumps(observation)}).encode())
            assert status == 200, body
            np.testing.assert_array_equal(np.stack(json_numpy.loads(json.loads(body))), evaluated, err_msg=size)

    # Frames cropped on the robot (as `eval libero` prepares them) go to a server told not to crop again.
    with serve_in_thread(create_app(checkpoint, "off", center_crop=False, unnorm_key=KEY)) as url:
        preprocessing = json.loads(http(url, "/health")[1])["preprocessing"]
        assert preprocessing["center_crop"] is None and len(preprocessing["steps"]) == 1
        observation = {"full_image": preprocess_libero_frame(render, True), "instruction": instruction, "state": state,
                       "wrist_image": preprocess_libero_frame(wrist_render, True)}
        status, body, _ = http(url, "/act", json_numpy.dumps(observation).encode())
        assert status == 200, body
        np.testing.assert_array_equal(np.stack(json_numpy.loads(body)), evaluated)


def test_an_openvla_server_crops_nothing(server, tiny_checkpoint, renders, monkeypatch):
    """OpenVLA's deploy server hands the image to the processor as it came: no JPEG, no resize of its own, no
    crop. A robot sends the frame prepared as the checkpoint expects, e.g. `eval libero --no-center-crop`'s."""
    from ttf_vla.envs.preprocess import preprocess_libero_frame, rotate_180

    url, _ = server
    render = renders[0]
    seen = []
    processor = tiny_checkpoint.processor
    monkeypatch.setattr(tiny_checkpoint, "processor", lambda image: seen.append(image.copy()) or processor(image))
    assert json.loads(http(url, "/health")[1])["preprocessing"] == {"as": "OpenVLA's deploy.py", "steps": [], "center_crop": None}
    for i, frame in enumerate((preprocess_libero_frame(render, center_crop=False), rotate_180(render))):
        session = f"no-crop-{i}"
        action = act(url, frame, "pick up the ketchup", session=session)
        np.testing.assert_array_equal(seen[-1], frame)  # the processor got the frame as sent
        evaluated = OpenVLAPolicy(tiny_checkpoint, setting=TTF).act(frame, "pick up the ketchup", KEY)
        np.testing.assert_array_equal(action, evaluated)
    with pytest.raises(ValueError, match="OpenVLA's deploy server crops nothing"):
        create_app(tiny_checkpoint, TTF, center_crop=True)


def test_oft_requests_that_name_no_key_use_the_servers(oft_server, moving_frames):
    url, checkpoint = oft_server
    payload = {"full_image": moving_frames[0], "wrist_image": moving_frames[1], "state": [0.0] * 8, "instruction": "go"}
    status, body, _ = http(url, "/act", jsonnumpy.dumps(payload).encode())  # four keys, none named, no default
    assert status == 400 and "start the server with --unnorm-key" in json.loads(body)["error"]
    with pytest.raises(ValueError, match="unknown unnorm_key 'bridge_orig'"):
        create_app(checkpoint, "off", unnorm_key="bridge_orig")  # refused at start, not at the first request
    app = create_app(checkpoint, "off", unnorm_key="libero_goal_no_noops")
    with serve_in_thread(app) as url:
        assert json.loads(http(url, "/health")[1])["default_unnorm_key"] == "libero_goal_no_noops"
        default = jsonnumpy.loads(http(url, "/act", jsonnumpy.dumps(payload).encode())[1])
        named = jsonnumpy.loads(http(url, "/act", jsonnumpy.dumps({**payload, "unnorm_key": "libero_goal_no_noops"}).encode())[1])
        other = jsonnumpy.loads(http(url, "/act", jsonnumpy.dumps({**payload, "unnorm_key": KEY}).encode())[1])
    np.testing.assert_array_equal(np.stack(default), np.stack(named))
    assert not np.array_equal(np.stack(default), np.stack(other))  # the request's own key still wins


@pytest.mark.parametrize("change, message", [
    (lambda p: p.pop("wrist_image"), '"wrist_image" is missing'),
    (lambda p: p.pop("state"), '"state" is missing: this OpenVLA-OFT checkpoint reads a 8-d proprio'),
    (lambda p: p.update(state=[0.0] * 7), r'"state" must be 8 numbers .* got shape \[7\]'),
    (lambda p: p.update(state="high"), '"state" must be 8 numbers'),
    (lambda p: p.update(proprio=[0.0] * 8), 'send the proprio once'),
    (lambda p: p.update(image=p["full_image"]), 'send the image once'),
    (lambda p: p.update(wrist_image=p["full_image"][..., 0]), r'"wrist_image" must have shape \[H, W, 3\]'),
])
def test_oft_bad_input_names_the_field(oft_server, moving_frames, change, message):
    url, _ = oft_server
    payload = {"full_image": moving_frames[0], "wrist_image": moving_frames[1], "state": [0.0] * 8,
               "instruction": "pick up the milk", "unnorm_key": KEY, "session": "oft-bad"}
    change(payload)
    status, body, _ = http(url, "/act", jsonnumpy.dumps(payload).encode())
    assert status == 400
    assert re.search(message, json.loads(body)["error"]), body


def test_an_openvla_server_refuses_oft_fields(server, moving_frames):
    url, _ = server
    payload = {"image": moving_frames[0], "instruction": "pick up", "unnorm_key": KEY, "state": [0.0] * 8}
    status, body, _ = http(url, "/act", jsonnumpy.dumps(payload).encode())
    assert status == 400 and "state: OpenVLA-OFT inputs" in json.loads(body)["error"]


def test_oft_sessions_that_ask_together_share_the_towers_and_get_their_own_chunks(moving_frames):
    from ttf_vla.envs.preprocess import prepare_deploy_image
    from ttf_vla.models.oft import random_oft_checkpoint
    from ttf_vla.policies import OFTPolicy

    checkpoint = random_oft_checkpoint("tiny", seed=0)
    texts = {"oft-1": "pick up the milk", "oft-2": "pick up the milk", "oft-3": "put the bowl on the plate"}
    own = {s: OFTPolicy(checkpoint, setting=TTF) for s in texts}
    sizes = []
    with serve_in_thread(create_app(checkpoint, TTF, batch_window_ms=300.0, max_batch=4)) as url:
        for step in range(2):
            payloads = {s: {"full_image": moving_frames[step + i], "wrist_image": moving_frames[step + i + 1],
                            "state": np.full(8, 0.1 * i), "instruction": text, "unnorm_key": KEY, "session": s}
                        for i, (s, text) in enumerate(texts.items())}
            answers = _payloads_at_once(url, payloads)
            for session, payload in payloads.items():
                status, body, headers = answers[session]
                assert status == 200, body
                sizes.append(int(headers["x-ttf-batch"]))
                expected = own[session].act_chunk(prepare_deploy_image(payload["full_image"]),
                                                  prepare_deploy_image(payload["wrist_image"]), payload["state"],
                                                  payload["instruction"], KEY)
                np.testing.assert_allclose(np.stack(jsonnumpy.loads(body)), expected, atol=1e-5, rtol=0)
        batching = json.loads(http(url, "/health")[1])["batching"]
    assert max(sizes) > 1 and batching["queries"] == 6 and batching["forwards"] < 6
