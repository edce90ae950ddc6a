"""Our msgpack-numpy codec (openpi's wire format): round trips, openpi-client's bytes, and every refusal."""

from __future__ import annotations

import numpy as np
import pytest

msgpack = pytest.importorskip("msgpack")
from ttf_vla.serving.msgpack_numpy import MsgpackNumpyError, packb, unpackb  # noqa: E402


def sample() -> dict:
    return {"observation/image": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
            "observation/state": np.linspace(-1, 1, 8), "mask": np.array([True, False]), "ints": np.arange(-3, 3, dtype=np.int16),
            "empty": np.zeros((0, 4), np.float32), "prompt": "pick", "n": np.int64(-5), "flag": np.bool_(True),
            "half": np.float32(0.5), "nested": {"list": [1, 2.5, None, b"raw"]}}


def assert_same(decoded, expected) -> None:
    if isinstance(expected, (np.ndarray, np.generic)):
        assert type(decoded) is type(expected) and decoded.dtype == expected.dtype and decoded.shape == expected.shape
        np.testing.assert_array_equal(decoded, expected)
    elif isinstance(expected, dict):
        assert decoded.keys() == expected.keys()
        for key in expected:
            assert_same(decoded[key], expected[key])
    else:
        assert decoded == expected


def test_round_trip_keeps_every_dtype_shape_and_value():
    message = sample()
    decoded = unpackb(packb(message))
    assert_same(decoded, message)
    assert decoded["observation/image"].flags.writeable  # a copy of its own, not a view on the message
    # A view that is not C-contiguous travels in C order, as numpy's tobytes() writes it.
    strided = np.arange(24, dtype=np.float64).reshape(4, 6)[:, ::2]
    np.testing.assert_array_equal(unpackb(packb({"a": strided}))["a"], strided)


def test_the_wire_is_openpi_clients_byte_for_byte():
    openpi = pytest.importorskip("openpi_client.msgpack_numpy")
    message = sample()
    assert packb(message) == openpi.packb(message)  # the same maps, keys and order
    assert_same(unpackb(openpi.packb(message)), message)
    assert_same(openpi.unpackb(packb(message)), message)


@pytest.mark.parametrize("value", [np.array([object()], dtype=object), np.zeros(2, np.complex64), np.array(["a"]),
                                   np.zeros(1, dtype=[("x", "<f4")]), np.complex128(1j), object()])
def test_pack_refuses_what_does_not_travel(value):
    with pytest.raises(TypeError, match="cannot pack"):
        packb({"x": value})


def array_map(**fields) -> dict:
    base = {b"__ndarray__": True, b"data": bytes(6), b"dtype": "|u1", b"shape": [2, 3]}
    base.update({k.encode(): v for k, v in fields.items()})
    return base


def raw(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


@pytest.mark.parametrize("message, error", [
    (raw({"x": array_map(data=bytes(5))}), "holds 5 bytes, but shape [2, 3] of dtype |u1 needs 6"),
    (raw({"x": array_map(dtype="|O")}), "'|O' is not allowed"),
    (raw({"x": array_map(dtype="<c8", data=bytes(48))}), "'<c8' is not allowed"),
    (raw({"x": array_map(dtype="|V6", shape=[1])}), "'|V6' is not allowed"),
    (raw({"x": array_map(dtype="no-such-type")}), "is not a numpy type"),
    (raw({"x": array_map(dtype=7)}), '"dtype" must be a numpy type string'),
    (raw({"x": array_map(shape=[2, -3])}), "list of at most 32 non-negative integers"),
    (raw({"x": array_map(shape="2x3")}), "list of at most 32 non-negative integers"),
    (raw({"x": array_map(data="text")}), 'must be bin (raw bytes), got str'),
    (raw({"x": {**array_map(), b"extra": 1}}), "exactly __ndarray__ (true), data, dtype, shape"),
    (raw({"x": {b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}}), "300 does not fit"),
    (raw({"x": {b"__npgeneric__": True, b"data": "1", b"dtype": "<f4"}}), "cannot hold '1'"),
    (raw({"x": 1})[:-1], "incomplete input"),
    (raw({"x": 1}) + b"\x00", "trailing bytes"),
    (b"\xc1", "a byte that starts no msgpack value"),
    (raw(msgpack.ExtType(7, b"x")), "extension type 7"),
    (raw({1: 2}), "not allowed for map key"),
])
def test_unpack_refuses_a_malformed_message_and_says_why(message, error):
    with pytest.raises(MsgpackNumpyError) as refused:
        unpackb(message)
    assert error in str(refused.value)


def test_unpack_refuses_a_message_over_the_limit_before_parsing():
    message = packb({"x": np.zeros(1000, np.uint8)})
    assert unpackb(message, max_bytes=len(message))["x"].shape == (1000,)
    with pytest.raises(MsgpackNumpyError, match=f"message of {len(message)} bytes exceeds the limit of 999 bytes"):
        unpackb(message, max_bytes=999)
