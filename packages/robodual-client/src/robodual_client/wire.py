"""The wire format of the robodual policy server: msgpack, with numpy arrays as typed raw bytes.

Never pickle: a message is data only, so a malformed or hostile one can fail to decode but not
run code. Only plain numeric dtypes travel (no object arrays). Depends on numpy and msgpack only;
the server (`robodual.server`) imports it from here.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
MAX_NDIM = 32
_ND = "__ndarray__"
_DTYPES = {"bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "uint64",
           "float16", "float32", "float64"}


class WireError(ValueError):
    """A message that does not decode to a valid robodual message."""


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in _DTYPES:
            raise TypeError(f"arrays of dtype {obj.dtype} cannot be sent; use one of {sorted(_DTYPES)}")
        a = np.ascontiguousarray(obj)
        return {_ND: True, "dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send a {type(obj).__name__}")


def _hook(d: dict):
    if d.get(_ND) is not True:
        return d
    dtype, shape, data = d.get("dtype"), d.get("shape"), d.get("data")
    if not isinstance(dtype, str) or dtype not in _DTYPES:
        raise WireError(f"malformed array: dtype {dtype!r} is not allowed")
    if not isinstance(data, bytes):
        raise WireError("malformed array: 'data' must be bytes")
    if (not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM
            or not all(type(s) is int and s >= 0 for s in shape)):
        raise WireError(f"malformed array: shape must be a list of at most {MAX_NDIM} non-negative ints")
    # Python ints: a product of huge dimensions cannot wrap around as int64 would.
    if math.prod(shape) * np.dtype(dtype).itemsize != len(data):
        raise WireError(f"malformed array: {len(data)} bytes do not hold a {dtype} array of shape {tuple(shape)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def pack(message: dict) -> bytes:
    return msgpack.packb(message, default=_default, use_bin_type=True)


def unpack(data: bytes | str) -> dict:
    if not isinstance(data, bytes):
        raise WireError("expected a binary msgpack message, got a text frame")
    try:
        msg = msgpack.unpackb(data, object_hook=_hook, raw=False, strict_map_key=True)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several types for garbage
        raise WireError(f"not a msgpack message: {type(e).__name__}: {e}") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise WireError("a message must be a map with a string 'type'")
    return msg
