"""json-numpy format, `PolicyClient`, and the `serve` command."""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from ttf_vla.serving import jsonnumpy
from ttf_vla.serving.jsonnumpy import JsonNumpyError

KEY = "libero_object_no_noops"

ARRAYS = [
    np.arange(24, dtype=np.uint8).reshape(2, 4, 3),
    np.linspace(-1, 1, 7),
    np.arange(12, dtype=">i4").reshape(3, 4),
    np.arange(12, dtype=np.float32).reshape(3, 4).T,  # not C-contiguous
    np.array([True, False]),
    np.zeros((0, 3), dtype=np.int16),
    np.float32(1.5),
    np.int64(-3),
]


@pytest.mark.parametrize("array", ARRAYS, ids=lambda a: f"{a.dtype}{list(np.shape(a))}")
def test_jsonnumpy_round_trip(array):
    back = jsonnumpy.loads(jsonnumpy.dumps({"x": array}))["x"]
    assert type(back) is type(array) and back.dtype == array.dtype and np.shape(back) == np.shape(array)
    np.testing.assert_array_equal(back, array)
    if isinstance(back, np.ndarray):
        back[...] = back  # a writable copy, not a view of the decoded bytes


@pytest.mark.parametrize("array", ARRAYS, ids=lambda a: f"{a.dtype}{list(np.shape(a))}")
def test_jsonnumpy_matches_the_json_numpy_package(array):
    json_numpy = pytest.importorskip("json_numpy")
    ours, theirs = jsonnumpy.encode_array(array), json.loads(json_numpy.dumps(array))
    assert ours == {**theirs, "shape": list(theirs["shape"])}
    np.testing.assert_array_equal(json_numpy.loads(jsonnumpy.dumps(array)), array)
    np.testing.assert_array_equal(jsonnumpy.loads(json_numpy.dumps(array)), array)


def test_jsonnumpy_reads_plain_dtype_names():
    data = {"__numpy__": jsonnumpy.encode_array(np.arange(3, dtype=np.uint8))["__numpy__"], "dtype": "uint8", "shape": [3]}
    np.testing.assert_array_equal(jsonnumpy.decode_array(data), [0, 1, 2])


@pytest.mark.parametrize(
    "change, message",
    [
        ({"__numpy__": 5}, "base64 string"),
        ({"__numpy__": "@@@"}, "not valid base64"),
        ({"dtype": "nope"}, "not a numpy type"),
        ({"dtype": ["<f8"]}, "numpy type string"),
        ({"dtype": "O"}, "not allowed"),
        ({"dtype": "<f8,<f8"}, "not allowed"),
        ({"shape": [2, -1]}, "non-negative integers"),
        ({"shape": "3"}, "non-negative integers"),
        ({"shape": [4]}, "holds 3 bytes, but shape [4] of dtype |u1 needs 4"),
    ],
)
def test_jsonnumpy_refuses_bad_objects(change, message):
    data = {**jsonnumpy.encode_array(np.arange(3, dtype=np.uint8)), **change}
    with pytest.raises(JsonNumpyError, match=message.replace("[", r"\[").replace("]", r"\]").replace("|", r"\|")):
        jsonnumpy.decode_array(data)


# --------------------------------------------------------------------------- the client against a server


@pytest.fixture(scope="module")
def server_url(tiny_checkpoint):
    pytest.importorskip("fastapi")
    from ttf_vla.serving.server import create_app, serve_in_thread

    with serve_in_thread(create_app(tiny_checkpoint, "real-robot")) as url:
        yield url


def test_client_act_reset_info_health(server_url, tiny_checkpoint, moving_frames):
    from ttf_vla.serving.client import PolicyClient
    from ttf_vla.policies import OpenVLAPolicy

    client = PolicyClient(server_url, session="client-1")
    assert client.health()["status"] == "ok"
    reference = OpenVLAPolicy(tiny_checkpoint, setting="real-robot")
    for frame in moving_frames[:2]:
        np.testing.assert_array_equal(client.act(frame, "pick up the ketchup", KEY), reference.act(frame, "pick up the ketchup", KEY))
    assert client.last == {"session": "client-1", "episode": 0, "step": 1, "keyframe": False, "policy_ms": client.last["policy_ms"], "batch": 1}
    assert 0 < client.last["policy_ms"] < 60_000
    info = client.session_info()
    assert info["step"] == 2 and info["stats"]["queries"] == 2
    assert client.reset() == {"session": "client-1", "episode": 1, "step": 0} and client.last is None
    client.act(moving_frames[2], "pick up the ketchup", KEY)
    assert client.last["keyframe"] and client.last["episode"] == 1


def test_client_raises_the_server_message(server_url, moving_frames):
    from ttf_vla.serving.client import PolicyClient, PolicyServerError

    client = PolicyClient(server_url, session="client-2")
    with pytest.raises(PolicyServerError, match="unknown unnorm_key 'bridge_orig'") as error:
        client.act(moving_frames[0], "pick up", "bridge_orig")
    assert error.value.status == 400 and KEY in error.value.body["unnorm_keys"]
    with pytest.raises(PolicyServerError, match="dtype uint8") as error:
        client.act(moving_frames[0].astype(np.float32), "pick up", KEY)
    with pytest.raises(PolicyServerError, match="unknown session") as error:
        client.session_info()  # nothing valid was sent, so the session was never created
    assert error.value.status == 404


def test_client_uses_the_default_session_without_a_name(server_url, moving_frames):
    from ttf_vla.serving.client import PolicyClient

    client = PolicyClient(server_url)
    client.act(moving_frames[0], "pick up", KEY)
    assert client.last["session"] == "default" and client.session_info()["session"] == "default"


# --------------------------------------------------------------------------- the commands


def test_register_adds_serve_with_the_real_robot_default():
    from ttf_vla.serving.commands import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve", "--checkpoint", "ckpt"])
    assert (args.ttf, args.host, args.port, args.session_timeout) == ("real-robot", "127.0.0.1", 8000, 600.0)
    args = parser.parse_args(["robot", "--suite", "libero_goal", "--hz", "5"])
    assert args.url == "http://127.0.0.1:8000" and args.task == 0


def test_serve_command_loads_the_checkpoint_and_serves_it(tiny_checkpoint_dir, monkeypatch):
    pytest.importorskip("fastapi")
    from ttf_vla.models.openvla import Checkpoint
    from ttf_vla.serving import commands, server

    calls = []
    monkeypatch.setattr(server, "serve", lambda checkpoint, **options: calls.append((checkpoint, options)))
    assert commands.main(["serve", "--checkpoint", str(tiny_checkpoint_dir), "--port", "8123", "--session-timeout", "5"]) == 0
    (checkpoint, options), = calls
    assert isinstance(checkpoint, Checkpoint) and checkpoint.path == tiny_checkpoint_dir
    assert options == {
        "host": "127.0.0.1", "port": 8123, "log_level": "info", "ttf": "real-robot",
        "session_timeout_s": 5.0, "max_body_bytes": 16 * 1024 * 1024, "max_sessions": 64,
        "api_key": None, "max_instruction_chars": 2048, "max_batch": 8, "batch_window_ms": 5.0,
        "center_crop": None, "unnorm_key": None,
    }  # fmt: skip


def test_serve_command_loads_an_oft_checkpoint(tmp_path, monkeypatch):
    pytest.importorskip("fastapi")
    from ttf_vla.models.oft import OFTCheckpoint, make_oft_checkpoint
    from ttf_vla.serving import commands, server

    make_oft_checkpoint(tmp_path / "oft")
    calls = []
    monkeypatch.setattr(server, "serve", lambda checkpoint, **options: calls.append((checkpoint, options)))
    assert commands.main(["serve", "--checkpoint", str(tmp_path / "oft")]) == 0
    assert commands.main(["serve", "--checkpoint", str(tmp_path / "oft"), "--no-center-crop",
                          "--unnorm-key", "libero_goal_no_noops"]) == 0
    (checkpoint, options), (_, prepared) = calls
    assert isinstance(checkpoint, OFTCheckpoint) and options["ttf"] == "real-robot"
    assert (options["center_crop"], options["unnorm_key"]) == (None, None)  # OFT deploy's defaults: crop
    assert (prepared["center_crop"], prepared["unnorm_key"]) == (False, "libero_goal_no_noops")


@pytest.mark.slow
def test_serve_command_serves_until_stopped(tiny_checkpoint_dir, moving_frames):
    pytest.importorskip("fastapi")
    from ttf_vla.serving.client import PolicyClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    command = [sys.executable, "-m", "ttf_vla.serving.commands", "serve", "--checkpoint", str(tiny_checkpoint_dir),
               "--port", str(port), "--threads", "1", "--log-level", "warning"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        client = PolicyClient(f"http://127.0.0.1:{port}", session="cli", timeout_s=10)
        deadline = time.monotonic() + 60
        while True:
            try:
                health = client.health()
                break
            except OSError:
                assert process.poll() is None, process.communicate()[1].decode()
                assert time.monotonic() < deadline, "the server did not come up"
                time.sleep(0.2)
        assert health["ttf"]["tau"] == 0.01 and health["ttf"]["topk"] == 100  # the real-robot preset
        assert client.act(moving_frames[0], "pick up", KEY).shape == (7,)
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)
        process.stdout.close()
        process.stderr.close()


def test_serve_command_reports_a_bad_ttf_setting(tiny_checkpoint_dir, capsys):
    pytest.importorskip("fastapi")
    from ttf_vla.serving.commands import main

    assert main(["serve", "--checkpoint", str(tiny_checkpoint_dir), "--ttf", "nonsense"]) == 2
    assert "unknown TTF preset 'nonsense'" in capsys.readouterr().err


def test_urllib_is_not_routed_through_a_proxy(monkeypatch, server_url):
    from ttf_vla.serving.client import PolicyClient

    monkeypatch.setenv("http_proxy", "http://127.0.0.1:9")  # nothing listens there
    for name in ("no_proxy", "NO_PROXY"):  # which would exempt 127.0.0.1 from the proxy anyway
        monkeypatch.delenv(name, raising=False)
    assert PolicyClient(server_url).health()["status"] == "ok"  # the client's opener ignores proxies
