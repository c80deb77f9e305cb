"""The client's compiled reply reader (``_native.parse_reply``) against the Python decoder."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from clearance.proto import codec
from clearance.proto.messages import DistanceReply, PairResult
from clearance.server.native import _native

FIELDS = ("a", "b", "distance_m", "lower_bound_m", "point_a_world", "point_b_world", "direction_world", "margin_m",
          "within_margin")


def _wire(m: int, rng: np.random.Generator, version: int = 7) -> dict:
    specs = [type("S", (), {"a": f"link{i}", "b": "environment" if i % 2 else "läuft", "margin_m": 0.05 * (i + 1)})()
             for i in range(m)]
    table = rng.normal(size=(m, 11))
    table[::3, 0] = math.inf  # clear pairs: inf distance, NaN points
    table[::3, 2:8] = math.nan
    table[:, 0] = np.where(np.isinf(table[:, 0]), table[:, 0], np.abs(table[:, 0]) * 0.1)
    return DistanceReply.wire_from_table(specs, table, version, 1.5e-5, "fast", 4.2e-5)


def _same(x: DistanceReply, y: DistanceReply) -> None:
    assert (x.scene_version, x.compute_s, x.server_s, x.method) == (y.scene_version, y.compute_s, y.server_s, y.method)
    assert len(x.pairs) == len(y.pairs)
    for p, q in zip(x.pairs, y.pairs):
        assert isinstance(q, PairResult)
        for f in FIELDS:
            u, v = getattr(p, f), getattr(q, f)
            if isinstance(u, np.ndarray):
                assert v.shape == (3,) and v.dtype == np.float64
                np.testing.assert_array_equal(u, v)
            else:
                assert u == v or (u != u and v != v), f  # equal, or both NaN
                assert type(u) is type(v), f


@pytest.mark.parametrize("m, version", [(0, 0), (1, 200), (6, 70000), (20, 2**40)])
def test_compiled_reader_equals_the_python_decoder(m, version):
    data = codec.dumps(_wire(m, np.random.default_rng(m), version), codec.MSGPACK)
    assert _native.parse_reply(data) is not None
    _same(DistanceReply.from_wire(codec.loads(data, codec.MSGPACK)), DistanceReply.decode(data))


def test_the_arrays_are_writable_and_independent_per_pair():
    r = DistanceReply.decode(codec.dumps(_wire(3, np.random.default_rng(0)), codec.MSGPACK))
    r.pairs[0].point_a_world[0] = 99.0  # like the Python decoder's own arrays
    assert r.pairs[0].point_b_world[0] != 99.0 and r.pairs[1].point_a_world[0] != 99.0


@pytest.mark.parametrize("change", ["json", "key order", "float32", "int distance", "extra key", "nil", "trailing"])
def test_other_layouts_go_to_the_python_decoder(change):
    w = _wire(2, np.random.default_rng(1))
    kw = {}
    if change == "key order":
        w = dict(reversed(list(w.items())))
    elif change == "float32":
        kw["use_single_float"] = True
    elif change == "int distance":
        w["pairs"][1]["distance_m"] = 0
    elif change == "extra key":
        w["pairs"][0]["note"] = "x"
    elif change == "nil":
        w["pairs"][0]["lower_bound_m"] = None
    data = codec.dumps(w, codec.JSON) if change == "json" else msgpack.packb(w, use_bin_type=True, **kw)
    if change == "trailing":
        data += b"\xc0"
    assert _native.parse_reply(data) is None
    if change in ("key order", "float32", "int distance", "extra key"):
        fmt = codec.JSON if change == "json" else codec.MSGPACK
        assert DistanceReply.decode(data, fmt).pairs[0].a == "link0"  # the Python decoder reads it


def test_no_crash_on_any_prefix_or_mutation():
    data = codec.dumps(_wire(3, np.random.default_rng(2)), codec.MSGPACK)
    for n in range(len(data)):
        assert _native.parse_reply(data[:n]) is None
    rng = np.random.default_rng(3)
    for _ in range(3000):
        b = bytearray(data)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
            b[i] = int(rng.integers(0, 256))
        got = _native.parse_reply(bytes(b))
        if got is not None:  # then the Python decoder reads the same
            _same(DistanceReply.from_wire(codec.loads(bytes(b), codec.MSGPACK)), DistanceReply._from_rows(*got))
    assert _native.parse_reply(bytearray(data)) is None and _native.parse_reply("text") is None
