"""Payload codec: msgpack (default) or JSON, derived from the message schema (msgspec Structs).

Arrays travel as ``{"dtype": "<f8", "shape": [n, 3], "data": <bytes>}`` in
msgpack (little-endian, C order) and as plain nested lists in JSON; a 1-D
float64 array (a point, a direction, a joint vector) is a list of numbers in both.
Decoders accept either form in either encoding. JSON has no inf / NaN: they
are written as ``null`` (and read back as inf for distances, NaN for points).

``encode(msg, fmt)`` / ``decode(data, Type, fmt)`` turn a Struct of
proto.messages into bytes and back; every field's type, default and check
comes from the Struct, so there is one decoder, one encoder and one validator
per message. ``loads`` / ``dumps`` are the same codec for plain maps.
"""
from __future__ import annotations

import json
import math
import re
from typing import Any, TypeVar

import msgspec
import numpy as np

from clearance.proto.errors import DecodeError, InvalidInput

MSGPACK = "application/msgpack"
JSON = "application/json"
#: dtype strings accepted in array maps (little-endian floats and ints).
ARRAY_DTYPES = ("<f8", "<f4", "<i4", "<i8")

M = TypeVar("M")


def format_of(encoding: Any) -> str:
    """The payload format of a Zenoh encoding: JSON for ``application/json`` (and
    ``text/json``), msgspec for everything else (including none given)."""
    enc = str(encoding) if encoding is not None else ""
    return JSON if ("json" in enc) else MSGPACK


# ------------------------------------------------------------------ arrays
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

    Returns a float64 array for lists (null = NaN); for array maps the declared
    dtype (a read-only view of the bytes).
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
            return np.array(v, dtype=np.float64)  # None (JSON's null) -> NaN
        except (TypeError, ValueError) as exc:
            raise InvalidInput(f"{what}: expected a (nested) list of numbers, got {exc}") from None
    raise InvalidInput(f"{what}: expected an array map {{dtype, shape, data}} or a list, got {type(v).__name__}")


def _enc_msgpack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        # points, directions and joint vectors as lists: what a peer writes by hand
        return obj.tolist() if obj.ndim == 1 and obj.dtype == np.float64 else array_to_wire(obj, MSGPACK)
    if isinstance(obj, np.generic):
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def _enc_json(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()  # non-finite floats become null (msgspec)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (bytes, bytearray, memoryview)):
        raise InvalidInput("JSON cannot carry bytes; send arrays as nested lists")
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


def _dec_hook(t: type, obj: Any) -> Any:
    if t is np.ndarray:
        return array_from_wire(obj, "array")
    raise NotImplementedError(f"no decoder for {t}")


_ENCODERS = {MSGPACK: msgspec.msgpack.Encoder(enc_hook=_enc_msgpack), JSON: msgspec.json.Encoder(enc_hook=_enc_json)}
_DECODERS: dict[tuple[type, str], Any] = {}


# ------------------------------------------------------------------ messages
def encode(msg: Any, fmt: str = MSGPACK) -> bytes:
    """The bytes of a message (a Struct of proto.messages) or a plain map."""
    try:
        return _ENCODERS[fmt].encode(msg)
    except KeyError:
        raise InvalidInput(f"format: expected {MSGPACK!r} or {JSON!r}, got {fmt!r}") from None


#: The one rule for an empty payload, on every key: it is the empty map.
EMPTY = {MSGPACK: b"\x80", JSON: b"{}"}


def decode(data: bytes, type_: type[M], fmt: str = MSGPACK) -> M:
    """A message of ``type_`` from bytes: DecodeError when they are not a map of
    ``fmt``, InvalidInput naming the field when a field is wrong. No bytes at
    all are the empty map (``{}``)."""
    if len(data) == 0:
        data = EMPTY.get(fmt, data)
    dec = _DECODERS.get((type_, fmt))
    if dec is None:
        mod = msgspec.json if fmt == JSON else msgspec.msgpack
        dec = _DECODERS[(type_, fmt)] = mod.Decoder(type_, dec_hook=_dec_hook)
    try:
        return dec.decode(data)
    except msgspec.ValidationError as exc:
        text = str(exc)
        if text.startswith("Expected `object`, got") and (text.endswith("- at `$`") or " - at `" not in text):
            try:  # one value of another type, or not even one value?
                (msgspec.json if fmt == JSON else msgspec.msgpack).decode(data)
            except (msgspec.DecodeError, RecursionError) as exc2:
                raise _undecodable(data, fmt, exc2) from None
            got = _words(text.split("got `")[1].split("`")[0])
            raise DecodeError(f"payload: expected a map ({fmt}), got {got}") from None
        raise InvalidInput(_readable(text)) from None
    except (msgspec.DecodeError, RecursionError) as exc:  # RecursionError: nested too deeply
        raise _undecodable(data, fmt, exc) from None


def convert(obj: Any, type_: type[M]) -> M:
    """A message of ``type_`` from already decoded builtins (a map of lists, numbers, ...); InvalidInput naming the field."""
    try:
        return msgspec.convert(obj, type_, dec_hook=_dec_hook)
    except msgspec.ValidationError as exc:
        raise InvalidInput(_readable(str(exc))) from None


def _undecodable(data: bytes, fmt: str, exc: Exception) -> DecodeError:
    if fmt == JSON:  # say which constant: JSON has no NaN / Infinity
        try:
            json.loads(data, parse_constant=_reject_constant)
        except DecodeError as named:
            return named
        except Exception:
            pass
    head = bytes(data[:16])
    return DecodeError(f"payload: expected a map ({fmt}), got {len(data)} undecodable bytes {head!r}... ({exc})")


_AT = re.compile(r"^(.*) - at `\$(.*)`$", re.S)
#: msgspec's "a key of the map at <path> is of the wrong type" (``... - at `key` in `$.poses```)
_AT_KEY = re.compile(r"^Expected `([^`]*)`, got `([^`]*)` - at `key` in `\$(.*)`$", re.S)
_MISSING = re.compile(r"Object missing required field `([^`]*)`")
_EXPECTED = re.compile(r"Expected `([^`]*)`, got `([^`]*)`")
#: msgspec's type names in words
_WORDS = {"object": "a map", "array": "a list", "str": "a string", "int": "an integer", "float": "a number",
          "bool": "true or false", "null": "null", "bytes": "bytes"}


def _words(names: str) -> str:
    return " or ".join(_WORDS.get(n.strip(), n.strip()) for n in names.split("|"))


def _readable(text: str) -> str:
    """A msgspec validation message in this package's words: ``<field path>: expected X, got Y``."""
    k = _AT_KEY.match(text)
    if k:  # a map key, not a value: name the map (the payload itself at the top)
        path = k.group(3).lstrip(".")
        what = "field names" if not path else "names"
        return (f"{path or 'payload'}: expected {what} as the map's keys ({_words(k.group(1))}), "
                f"got {_words(k.group(2))}")
    m = _AT.match(text)
    msg, path = (m.group(1), m.group(2).lstrip(".")) if m else (text, "")
    msg = _MISSING.sub(lambda g: f"missing field {g.group(1)!r}", msg)
    msg = _EXPECTED.sub(lambda g: f"expected {_words(g.group(1))}, got {_words(g.group(2))}", msg)
    return f"{path}: {msg}" if path else msg


# ------------------------------------------------------------------ plain maps
def _reject_constant(name: str) -> Any:
    raise DecodeError(f"JSON: {name} is not JSON; write null for 'none' / 'infinite'")


def loads(data: bytes, fmt: str) -> dict[str, Any]:
    """Decode one map with string keys (no schema); raises DecodeError with what arrived."""
    obj = decode(data, dict[str, Any], fmt) if fmt in (MSGPACK, JSON) else None
    if obj is None:
        raise DecodeError(f"format: expected {MSGPACK!r} or {JSON!r}, got {fmt!r}")
    return obj


def dumps(obj: dict[str, Any], fmt: str) -> bytes:
    return encode(obj, fmt)
