"""json-numpy wire format, our own implementation: arrays as ``{"__numpy__": base64, "dtype": str, "shape": list}``.

Compatible with the `json-numpy` package (what OpenVLA's deploy server and its clients use): ``__numpy__``
holds the array's raw C-order bytes in base64, ``dtype`` its numpy type string (``"|u1"``, ``"<f8"``; plain
names such as ``"uint8"`` are read too) and ``shape`` its shape (``[]`` for a numpy scalar). Decoding checks
every field and raises :class:`JsonNumpyError` (a ``ValueError``) with a message that says what is wrong;
object and structured dtypes are refused.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from typing import Any

import numpy as np

__all__ = ["JsonNumpyError", "encode_array", "decode_array", "default", "object_hook", "dumps", "loads"]


class JsonNumpyError(ValueError):
    """A json-numpy object that cannot be decoded."""


def encode_array(array: np.ndarray | np.generic) -> dict:
    array = np.asarray(array)
    if array.dtype.kind in "OV":
        raise TypeError(f"cannot encode arrays of dtype {array.dtype} as json-numpy")
    return {
        "__numpy__": base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii"),
        "dtype": array.dtype.str,
        "shape": list(array.shape),
    }


def decode_array(obj: dict) -> np.ndarray | np.generic:
    """The array (a writable copy) or, for shape ``[]``, the numpy scalar of a json-numpy object."""
    data, dtype, shape = obj.get("__numpy__"), obj.get("dtype"), obj.get("shape")
    if not isinstance(data, str):
        raise JsonNumpyError(f'"__numpy__" must be a base64 string, got {type(data).__name__}')
    if not isinstance(dtype, str):
        raise JsonNumpyError(f'"dtype" must be a numpy type string such as "|u1" or "uint8", got {dtype!r}')
    try:
        dt = np.dtype(dtype)
    except (TypeError, ValueError):
        raise JsonNumpyError(f'"dtype" {dtype!r} is not a numpy type') from None
    if dt.kind in "OV" or dt.itemsize == 0:
        raise JsonNumpyError(f'"dtype" {dtype!r} is not allowed (object, structured and empty dtypes are refused)')
    if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise JsonNumpyError(f'"shape" must be a list of non-negative integers, got {shape!r}')
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        raise JsonNumpyError('"__numpy__" is not valid base64') from None
    expected = math.prod(shape) * dt.itemsize
    if len(raw) != expected:
        raise JsonNumpyError(f'"__numpy__" holds {len(raw)} bytes, but shape {list(shape)} of dtype {dt.str} needs {expected}')
    array = np.frombuffer(raw, dtype=dt).reshape(shape).copy()
    return array[()] if not shape else array


def default(obj: Any) -> dict:
    """`json.dumps(..., default=default)` hook."""
    if isinstance(obj, (np.ndarray, np.generic)):
        return encode_array(obj)
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def object_hook(obj: dict) -> Any:
    """`json.loads(..., object_hook=object_hook)` hook."""
    return decode_array(obj) if "__numpy__" in obj else obj


def dumps(obj: Any, **kwargs) -> str:
    return json.dumps(obj, default=default, **kwargs)


def loads(text: str | bytes, **kwargs) -> Any:
    return json.loads(text, object_hook=object_hook, **kwargs)
