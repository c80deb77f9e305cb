"""Only numbers are joint values: a bool, a string (``"0.1"``, ``"nan"``) or bytes in q is refused on
every path that takes joint values -- DistanceRequest, DistanceBatchRequest and MotionCheckRequest in msgpack and
JSON, and the robot models' q_vector -- and the message names the index and the type that came."""
from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from clearance.proto import codec
from clearance.proto.checks import check_joint_values
from clearance.proto.errors import InvalidInput
from clearance.proto.messages import DistanceBatchRequest, DistanceRequest, MotionCheckRequest

#: (a bad element, the type the message must name); JSON has no bytes
BAD = [(True, "bool True"), (False, "bool False"), ("0.1", "str '0.1'"), ("nan", "str 'nan'"), (b"0.1", "bytes b'0.1'"),
       (None, "NoneType None"), ([0.1], "list [0.1]"), ({"x": 1}, "dict")]


def _payload(obj: dict, fmt: str) -> bytes:
    return msgpack.packb(obj) if fmt == codec.MSGPACK else json.dumps(obj).encode()


def _cases(fmt: str):
    return [(v, t) for v, t in BAD if not (fmt == codec.JSON and isinstance(v, bytes))]


@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_distance_request_q_numbers_only(fmt):
    assert DistanceRequest.decode(_payload({"robot": "r", "q": [0, 1.5, -2]}, fmt), fmt).q.tolist() == [0.0, 1.5, -2.0]
    for value, named in _cases(fmt):
        for index in (0, 2):
            q = [0.0, 0.0, 0.0]
            q[index] = value
            with pytest.raises(InvalidInput) as info:
                DistanceRequest.decode(_payload({"robot": "r", "q": q}, fmt), fmt)
            assert str(info.value).startswith(f"q[{index}]: expected a number (int or float), got {named}"), str(info.value)


@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_distance_request_q_map_numbers_only(fmt):
    for value, named in _cases(fmt):
        if value is None and fmt == codec.JSON:
            continue  # JSON's null in a map reads as a missing number: the same refusal, said as NaN-free numbers
        with pytest.raises(InvalidInput, match=rf"q: joint 'j2': expected a number \(int or float\), got {named.split()[0]}"):
            DistanceRequest.decode(_payload({"robot": "r", "q": {"j1": 0.0, "j2": value}}, fmt), fmt)


@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_distance_batch_q_numbers_only(fmt):
    ok = DistanceBatchRequest.decode(_payload({"robot": "r", "q": [[0, 1.0], [2, 3.5]]}, fmt), fmt)
    assert ok.q.dtype == np.float64 and ok.q.tolist() == [[0.0, 1.0], [2.0, 3.5]] and ok.k == 2
    for value, named in _cases(fmt):
        with pytest.raises(InvalidInput) as info:
            DistanceBatchRequest.decode(_payload({"robot": "r", "q": [[0.0, 0.0], [0.0, value]]}, fmt), fmt)
        assert str(info.value).startswith(f"q[1][1]: expected a number (int or float), got {named}"), str(info.value)
    with pytest.raises(InvalidInput, match=r"q\[0\]\[1\]: expected a finite number, got nan"):
        DistanceBatchRequest(robot="r", q=np.array([[0.0, np.nan]]))
    with pytest.raises(InvalidInput, match="expected a list of lists"):
        DistanceBatchRequest.decode(_payload({"robot": "r", "q": [0.0, 1.0]}, fmt), fmt)
    with pytest.raises(InvalidInput, match="rows of equal length"):
        DistanceBatchRequest.decode(_payload({"robot": "r", "q": [[0.0, 1.0], [2.0]]}, fmt), fmt)


def test_distance_batch_q_array_maps():
    """The packed form stays: a numeric array map is joint values; a batch built in Python with an array too."""
    q = np.arange(6, dtype=np.float64).reshape(3, 2)
    req = DistanceBatchRequest.decode(msgpack.packb({"robot": "r", "q": codec.array_to_wire(q, codec.MSGPACK)}))
    assert req.q.tolist() == q.tolist()
    assert DistanceBatchRequest.decode(DistanceBatchRequest(robot="r", q=q).encode()).q.tolist() == q.tolist()
    with pytest.raises(InvalidInput, match="expected an array of numbers, got array of shape"):
        DistanceBatchRequest(robot="r", q=np.array([["0.1", "0.2"]]))


@pytest.mark.parametrize("fmt", [codec.MSGPACK, codec.JSON])
def test_motion_check_q_numbers_only(fmt):
    for field in ("q0", "q1"):
        for value, named in _cases(fmt):
            obj = {"robot": "r", "q0": [0.0, 0.0], "q1": [0.0, 0.0]}
            obj[field] = [value, 0.0]
            with pytest.raises(InvalidInput) as info:
                MotionCheckRequest.decode(_payload(obj, fmt), fmt)
            assert str(info.value).startswith(f"{field}[0]: expected a number (int or float), got {named}"), str(info.value)


def test_check_joint_values():
    assert check_joint_values((1, np.float32(2.5), np.int64(3))).tolist() == [1.0, 2.5, 3.0]
    assert check_joint_values(np.array([1, 2], dtype=np.int32)).dtype == np.float64
    for arr in (np.array([True, False]), np.array(["0.1"]), np.array([b"0.1"]), np.array([0.1, "x"], dtype=object)):
        with pytest.raises(InvalidInput, match="expected an array of numbers"):
            check_joint_values(arr)
    with pytest.raises(InvalidInput, match=r"q\[1\]: expected a finite number, got inf"):
        check_joint_values([0.0, float("inf")])
    with pytest.raises(InvalidInput, match=r"beyond float64"):
        check_joint_values([10**400])
    assert np.isnan(check_joint_values([float("nan")], finite=False)[0])
