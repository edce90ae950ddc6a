"""openpi's msgpack-numpy wire format, our own implementation (read from `openpi_client.msgpack_numpy`, 0.1.2).

Plain msgpack, with two maps standing for numpy values (their keys are msgpack *bin*, i.e. Python bytes, as
openpi's client packs them):

    array   {b"__ndarray__": True, b"data": <bin: the raw C-order bytes>, b"dtype": <str: "|u1", "<f4", ...>,
             b"shape": <array of ints>}
    scalar  {b"__npgeneric__": True, b"data": <its Python value>, b"dtype": <str>}

Decoding checks every field and raises :class:`MsgpackNumpyError` (a ``ValueError``) saying what is wrong.
Only bool, integer and float dtypes travel (object, structured, complex, string and time types are refused:
a server needs none, and object arrays are how pickle gets in). A message over ``max_bytes`` is refused before
it is parsed.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

__all__ = ["MsgpackNumpyError", "packb", "unpackb", "ALLOWED_KINDS"]

ALLOWED_KINDS = "biuf"  # numpy dtype kinds: bool, signed int, unsigned int, float
_KINDS = "bool, integer or float (a type string such as '|u1', '<f4', '<f8')"
_ARRAY, _SCALAR = b"__ndarray__", b"__npgeneric__"
_ARRAY_KEYS = {_ARRAY, b"data", b"dtype", b"shape"}
_SCALAR_KEYS = {_SCALAR, b"data", b"dtype"}
MAX_DIMS = 32


class MsgpackNumpyError(ValueError):
    """A message that is not valid msgpack-numpy."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)):
        if obj.dtype.kind not in ALLOWED_KINDS:
            raise TypeError(f"cannot pack dtype {obj.dtype} as msgpack-numpy: only {_KINDS} arrays travel")
        if isinstance(obj, np.generic):
            return {_SCALAR: True, b"data": obj.item(), b"dtype": obj.dtype.str}
        return {_ARRAY: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    raise TypeError(f"cannot pack an object of type {type(obj).__name__} as msgpack-numpy")


def packb(obj: Any) -> bytes:
    """`obj` (dicts, lists, str, bytes, numbers, None, numpy arrays and scalars) as msgpack-numpy bytes."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def _dtype(value: Any) -> np.dtype:
    if not isinstance(value, str):
        raise MsgpackNumpyError(f'"dtype" must be a numpy type string such as "|u1" or "<f4", got {type(value).__name__}')
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError):
        raise MsgpackNumpyError(f'"dtype" {value!r} is not a numpy type') from None
    if dtype.kind not in ALLOWED_KINDS or dtype.itemsize == 0:
        raise MsgpackNumpyError(f'"dtype" {value!r} is not allowed: only {_KINDS} travel')
    return dtype


def _decode_array(obj: dict) -> np.ndarray:
    if set(obj) != _ARRAY_KEYS or obj[_ARRAY] is not True:
        raise MsgpackNumpyError(f"an array map holds exactly __ndarray__ (true), data, dtype, shape as bin keys; got "
                                f"{sorted(k.decode('utf-8', 'replace') if isinstance(k, bytes) else str(k) for k in obj)}")
    dtype, data, shape = _dtype(obj[b"dtype"]), obj[b"data"], obj[b"shape"]
    if not isinstance(data, bytes):
        raise MsgpackNumpyError(f'an array\'s "data" must be bin (raw bytes), got {type(data).__name__}')
    if (not isinstance(shape, list) or len(shape) > MAX_DIMS
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise MsgpackNumpyError(f'an array\'s "shape" must be a list of at most {MAX_DIMS} non-negative integers, got {shape!r}')
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise MsgpackNumpyError(f'an array\'s "data" holds {len(data)} bytes, but shape {shape} of dtype {dtype.str} '
                                f'needs {expected}')
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()  # a writable array of its own


def _decode_scalar(obj: dict) -> np.generic:
    if set(obj) != _SCALAR_KEYS or obj[_SCALAR] is not True:
        raise MsgpackNumpyError("a numpy scalar map holds exactly __npgeneric__ (true), data, dtype as bin keys")
    dtype, data = _dtype(obj[b"dtype"]), obj[b"data"]
    # bool for kind b, int for the integers, int or float for floats: nothing that numpy would have to guess at.
    fits = isinstance(data, bool) if dtype.kind == "b" else (
        isinstance(data, int) and not isinstance(data, bool) if dtype.kind in "iu" else
        isinstance(data, (int, float)) and not isinstance(data, bool))
    if not fits:
        raise MsgpackNumpyError(f'a numpy scalar of dtype {dtype.str} cannot hold {data!r}')
    try:
        return dtype.type(data)
    except OverflowError:
        raise MsgpackNumpyError(f"{data!r} does not fit a numpy scalar of dtype {dtype.str}") from None


def _object_hook(obj: dict) -> Any:
    if _ARRAY in obj:
        return _decode_array(obj)
    if _SCALAR in obj:
        return _decode_scalar(obj)
    return obj


def _ext_hook(code: int, data: bytes) -> Any:
    raise MsgpackNumpyError(f"msgpack extension type {code} is not part of msgpack-numpy")


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """The value of a msgpack-numpy message; :class:`MsgpackNumpyError` when it is malformed or too large."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MsgpackNumpyError(f"a msgpack-numpy message is bytes, got {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise MsgpackNumpyError(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        return msgpack.unpackb(data, object_hook=_object_hook, ext_hook=_ext_hook, raw=False, strict_map_key=True)
    except MsgpackNumpyError:
        raise
    except msgpack.ExtraData:
        raise MsgpackNumpyError("trailing bytes after the message's one msgpack value") from None
    except (ValueError, TypeError, RecursionError) as error:  # truncated, malformed, bad UTF-8, a non-string key, too deep
        raise MsgpackNumpyError(f"not valid msgpack: {str(error) or 'a byte that starts no msgpack value'}") from None
