"""The client's reply decoder (the schema's, msgspec) on the server's layout and on every other one."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from clearance.proto import codec
from clearance.proto.errors import ClearanceError
from clearance.proto.messages import DistanceReply, Pair, PairResult

FIELDS = ("a", "b", "distance_m", "lower_bound_m", "point_a_world", "point_b_world", "direction_world", "margin_m",
          "within_margin")


def _reply(m: int, rng: np.random.Generator, version: int = 7) -> DistanceReply:
    specs = [Pair(f"link{i}", "environment" if i % 2 else "floor_2.b", 0.05 * (i + 1)) for i in range(m)]
    table = rng.normal(size=(m, 11))
    table[::3, 0] = math.inf  # clear pairs: inf distance, NaN points
    table[::3, 2:8] = math.nan
    table[:, 0] = np.where(np.isinf(table[:, 0]), table[:, 0], np.abs(table[:, 0]) * 0.1)
    return DistanceReply.from_table(specs, table, version, 1.5e-5, "fast", 4.2e-5)


def _same(x: DistanceReply, y: DistanceReply) -> None:
    assert (x.scene_version, x.compute_s, x.server_s, x.method) == (y.scene_version, y.compute_s, y.server_s, y.method)
    assert x.min_distance_m == y.min_distance_m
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
@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_a_reply_survives_encode_and_decode(m, version, fmt):
    r = _reply(m, np.random.default_rng(m), version)
    _same(r, DistanceReply.decode(r.encode(fmt), fmt))


def test_the_arrays_are_writable_and_independent_per_pair():
    r = DistanceReply.decode(_reply(3, np.random.default_rng(0)).encode())
    r.pairs[0].point_a_world[0] = 99.0
    assert r.pairs[0].point_b_world[0] != 99.0 and r.pairs[1].point_a_world[0] != 99.0


@pytest.mark.parametrize("change", ["key order", "float32", "int distance", "extra key", "nil", "missing optional"])
def test_other_layouts_decode_alike(change):
    """A peer in another language may order keys, size floats and ints as it likes, add fields or send nil."""
    r = _reply(2, np.random.default_rng(1))
    w = msgpack.unpackb(r.encode())
    kw = {}
    if change == "key order":
        w = dict(reversed(list(w.items())))
        w["pairs"] = [dict(reversed(list(p.items()))) for p in w["pairs"]]
    elif change == "float32":
        kw["use_single_float"] = True
    elif change == "int distance":
        w["pairs"][1]["distance_m"] = 0
    elif change == "extra key":
        w["pairs"][0]["note"] = "x"
        w["future"] = [1, 2]
    elif change == "nil":
        w["pairs"][0]["lower_bound_m"] = None  # null: inf, as JSON writes it
    elif change == "missing optional":
        del w["min_distance_m"], w["server_s"]
    got = DistanceReply.decode(msgpack.packb(w, use_bin_type=True, **kw))
    assert [p.a for p in got.pairs] == ["link0", "link1"]
    if change == "int distance":
        assert got.pairs[1].distance_m == 0.0
    if change == "nil":
        assert got.pairs[0].lower_bound_m == math.inf
    if change == "missing optional":
        assert got.min_distance_m == min(p.distance_m for p in got.pairs) and got.server_s == 0.0


def test_trailing_bytes_and_truncations_are_refused():
    data = _reply(3, np.random.default_rng(2)).encode()
    with pytest.raises(ClearanceError):
        DistanceReply.decode(data + b"\xc0")
    for n in range(len(data)):
        with pytest.raises(ClearanceError):
            DistanceReply.decode(data[:n])


def test_mutations_decode_or_raise_a_clearance_error_only():
    data = _reply(3, np.random.default_rng(2)).encode()
    rng = np.random.default_rng(3)
    decoded = 0
    for _ in range(3000):
        b = bytearray(data)
        for i in rng.integers(0, len(b), size=int(rng.integers(1, 4))):
            b[i] = int(rng.integers(0, 256))
        try:
            r = DistanceReply.decode(bytes(b))
        except ClearanceError:
            continue
        decoded += 1
        assert all(isinstance(p, PairResult) and p.point_a_world.shape == (3,) for p in r.pairs)
    assert decoded > 0  # a changed float byte still decodes
