"""Bad input never hurts the server: each kind gets an error reply with a code, one log line, and serving goes on."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest
from integration.zutil import pose_z, upload_basic

from clearance.client.errors import ServerError
from clearance.proto import codec, keys

pytestmark = pytest.mark.timeout(90)

EYE = np.eye(4).ravel().tolist()
NAN_T = EYE[:3] + [float("nan")] + EYE[4:]


def _mp(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


# (label, key leaf, payload, encoding, expected code, fragment of the message)
CASES = [
    ("garbage bytes", "distance", b"\xc1\x00\xff\xfe garbage", None, "decode_error", "undecodable"),
    ("empty payload", "distance", b"", codec.MSGPACK, "invalid_argument", "expected 'poses'"),  # no bytes = {}
    ("not a map", "distance", _mp([1, 2, 3]), codec.MSGPACK, "decode_error", "expected a map (application/msgpack), got a list"),
    ("bad json", "distance", b"{poses: ", codec.JSON, "decode_error", "undecodable"),
    ("json NaN", "distance", b'{"poses": {"arm": {"T": [NaN]}}}', codec.JSON, "decode_error", "NaN"),
    ("missing poses", "distance", _mp({"margin_m": 0.1}), codec.MSGPACK, "invalid_argument", "expected 'poses'"),
    ("wrong type poses", "distance", _mp({"poses": "arm"}), codec.MSGPACK, "invalid_argument", "expected a map"),
    ("wrong type exact", "distance", _mp({"poses": {"arm": {"T": EYE}}, "exact": "yes"}), codec.MSGPACK, "invalid_argument", "exact"),
    ("NaN pose", "distance", _mp({"poses": {"arm": {"T": NAN_T}}}), codec.MSGPACK, "invalid_argument", "finite"),
    ("inf margin", "distance", _mp({"poses": {"arm": {"T": EYE}}, "margin_m": float("inf")}), codec.MSGPACK, "invalid_argument", "margin_m"),
    ("not rigid", "distance", _mp({"poses": {"arm": {"T": [2.0] + EYE[1:]}}}), codec.MSGPACK, "invalid_argument", "rotation"),
    ("unknown object", "distance", _mp({"poses": {"ghost": {"T": EYE}}}), codec.MSGPACK, "not_found", "ghost"),
    ("unknown pair", "distance", _mp({"poses": {"arm": {"T": EYE}}, "pairs": [["arm", "ghost"]]}), codec.MSGPACK, "not_found", "ghost"),
    ("unknown robot", "distance", _mp({"poses": {}, "robot": "ghost", "q": [0.0]}), codec.MSGPACK, "not_found", "robot"),
    ("unknown method", "distance", _mp({"poses": {"arm": {"T": EYE}}, "method": "magic"}), codec.MSGPACK, "invalid_argument", "method"),
    ("missing pose", "distance", _mp({"poses": {}}), codec.MSGPACK, "invalid_argument", "missing"),
    ("bad array map", "distance", _mp({"poses": {"arm": {"T": {"dtype": "<f8", "shape": [4, 4], "data": b"x"}}}}), codec.MSGPACK, "invalid_argument", "bytes"),
    ("cloud garbage", "cloud/newcloud", b"\x00\x01\x02", None, "decode_error", "undecodable"),
    ("cloud inf point", "cloud/newcloud", _mp({"op": "put", "points": [[0.0, 0.0, float("inf")]]}), codec.MSGPACK, "invalid_argument", "finite"),
    ("cloud NaN point json", "cloud/newcloud", b'{"op": "put", "points": [[0, 0, NaN]]}', codec.JSON, "decode_error", "NaN"),
    ("cloud bad shape", "cloud/newcloud", _mp({"op": "put", "points": [[0.0, 1.0]]}), codec.MSGPACK, "invalid_argument", "(n, 3)"),
    ("cloud no op", "cloud/newcloud", _mp({"points": [[0.0, 1.0, 2.0]]}), codec.MSGPACK, "invalid_argument", "'op'"),
    ("cloud pair unknown", "cloud/newcloud", _mp({"op": "put", "points": [[0.0, 1.0, 2.0]], "pairs": [{"a": "newcloud", "b": "ghost"}]}), codec.MSGPACK, "not_found", "ghost"),
    ("cloud pair margin", "cloud/newcloud", _mp({"op": "put", "points": [[0.0, 1.0, 2.0]], "pairs": [{"a": "newcloud", "b": "env", "margin_m": 5.0}]}), codec.MSGPACK, "invalid_argument", "range"),
    ("cloud delete unknown", "cloud/ghost", _mp({"op": "delete"}), codec.MSGPACK, "not_found", "ghost"),
    ("cloud empty payload", "cloud/newcloud", b"", codec.MSGPACK, "invalid_argument", "missing field 'op'"),
    ("cloud name with a slash", "cloud/a/b", _mp({"op": "get"}), codec.MSGPACK, "invalid_argument", "cloud name"),
    ("cloud name wildcard", "cloud/*", _mp({"op": "get"}), codec.MSGPACK, "invalid_argument", "cloud name"),
    ("objects garbage", "objects", b"\xc1\x00garbage", None, "decode_error", "undecodable"),
    ("stats not a map", "stats", _mp([1]), codec.MSGPACK, "decode_error", "expected a map"),
    ("oversized", "distance", b"\x00" * (1024 * 1024 + 1), None, "payload_too_large", "at most"),
    ("oversized put", "cloud/big", _mp({"op": "put", "points": {"dtype": "<f8", "shape": [50000, 3], "data": bytes(1_200_000)}}), codec.MSGPACK, "payload_too_large", "at most"),
]


def test_every_kind_of_bad_input_gets_an_error_reply(daemon_factory, client_factory):
    d = daemon_factory("--empty", "--max-payload-mib", "1")
    c = client_factory(d)
    upload_basic(c)
    good = c.distance({"arm": pose_z(0.3)})
    for label, leaf, payload, enc, code, fragment in CASES:
        kw = {"encoding": enc} if enc else {}
        replies = list(c.session.get(f"{keys.prefix(d.scene)}/{leaf}", payload=payload, timeout=5, **kw))
        assert len(replies) == 1, label
        err = replies[0].err
        assert err is not None, f"{label}: expected an error reply"
        body = codec.loads(err.payload.to_bytes(), codec.format_of(err.encoding))
        assert body["code"] == code, f"{label}: {body}"
        assert fragment in body["message"], f"{label}: {body['message']}"
        # ...and the server goes on serving
        assert c.distance({"arm": pose_z(0.3)}).pair("arm", "env").distance_m == good.pair("arm", "env").distance_m, label
    assert d.alive
    # one log line per bad request
    warnings = [ln for ln in d.log().splitlines() if "-> error" in ln]
    assert len(warnings) == len(CASES), "\n".join(warnings)
    # the scene is untouched by the refused puts
    assert {x.name for x in c.objects().clouds} == {"env", "arm"}
    assert c.stats().errors["decode_error"] >= 5


def test_client_raises_server_error_with_code(daemon_factory, client_factory):
    d = daemon_factory("--empty")
    c = client_factory(d)
    upload_basic(c)
    with pytest.raises(ServerError) as info:
        c.distance({"ghost": np.eye(4)})
    assert info.value.code == "not_found" and "ghost" in info.value.message
    with pytest.raises(ServerError) as info:
        c.put_cloud("x", [[0.0, 0.0, 0.0]], pairs=[("x", "env", 3.0)])
    assert info.value.code == "invalid_argument"
