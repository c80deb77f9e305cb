"""Payload codec: msgpack (default) or JSON maps with string keys, and explicit arrays.

Arrays travel as ``{"dtype": "<f8", "shape": [n, 3], "data": <bytes>}`` in
msgpack (little-endian, C order) and as plain nested lists in JSON. Decoders
accept either form in either encoding. JSON has no inf / NaN: they are written
as ``null`` (and read back as inf for distances, NaN for points).
"""
from __future__ import annotations

import json
import math
from typing import Any

import msgpack
import numpy as np

from clearance.proto.errors import DecodeError, InvalidInput

MSGPACK = "application/msgpack"
JSON = "application/json"
#: dtype strings accepted in array maps (little-endian floats and ints).
ARRAY_DTYPES = ("<f8", "<f4", "<i4", "<i8")


def format_of(encoding: Any) -> str:
    """The payload format of a Zenoh encoding: JSON for ``application/json`` (and
    ``text/json``), msgpack for everything else (including none given)."""
    enc = str(encoding) if encoding is not None else ""
    return JSON if ("json" in enc) else MSGPACK


def _reject_constant(name: str) -> Any:
    raise DecodeError(f"JSON: {name} is not JSON; write null for 'none' / 'infinite'")


def loads(data: bytes, fmt: str) -> dict[str, Any]:
    """Decode one request / reply map; raises DecodeError with what arrived."""
    try:
        if fmt == JSON:
            obj = json.loads(data, parse_constant=_reject_constant)
        else:
            obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except DecodeError:
        raise
    except Exception as exc:  # msgpack / json raise many types for garbage
        head = bytes(data[:16])
        raise DecodeError(f"payload: expected a {fmt} map, got {len(data)} undecodable bytes {head!r}... ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"payload: expected a {fmt} map with string keys, got {type(obj).__name__}")
    return obj


def dumps(obj: dict[str, Any], fmt: str) -> bytes:
    if fmt == JSON:
        return json.dumps(_json_safe(obj), allow_nan=False, separators=(",", ":")).encode()
    return msgpack.packb(obj, use_bin_type=True)


def _json_safe(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.ndarray):
        return _json_safe(v.tolist())
    if isinstance(v, (bytes, bytearray, memoryview)):
        raise InvalidInput("JSON cannot carry bytes; send arrays as nested lists")
    return v


def array_to_wire(a: np.ndarray, fmt: str) -> Any:
    """An array as the wire form of ``fmt`` (array map for msgpack, lists for JSON)."""
    if fmt == JSON:
        return np.asarray(a).tolist()
    a = np.ascontiguousarray(a)
    dt = a.dtype.newbyteorder("<")
    if a.dtype != dt:
        a = a.astype(dt)
    return {"dtype": dt.str, "shape": list(a.shape), "data": a.tobytes()}


def array_from_wire(v: Any, what: str) -> np.ndarray:
    """An array from its wire form (array map or nested lists); shape unchecked.

    Returns a float64 array for lists; for array maps the declared dtype (read-only view).
    """
    if isinstance(v, dict):
        dtype, shape, data = v.get("dtype"), v.get("shape"), v.get("data")
        if dtype not in ARRAY_DTYPES:
            raise InvalidInput(f"{what}: expected dtype one of {ARRAY_DTYPES}, got {dtype!r}")
        if not (isinstance(shape, list) and all(type(s) is int and s >= 0 for s in shape)):
            raise InvalidInput(f"{what}: expected shape as a list of non-negative ints, got {shape!r}")
        if not isinstance(data, (bytes, bytearray)):
            raise InvalidInput(f"{what}: expected data as bytes, got {type(data).__name__}")
        n = math.prod(shape)
        itemsize = int(dtype[2:])
        if len(data) != n * itemsize:
            raise InvalidInput(f"{what}: shape {shape} with dtype {dtype} needs {n * itemsize} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape)
    if isinstance(v, list):
        try:
            arr = np.array(v, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInput(f"{what}: expected a (nested) list of numbers, got {exc}") from None
        return arr
    raise InvalidInput(f"{what}: expected an array map {{dtype, shape, data}} or a list, got {type(v).__name__}")
