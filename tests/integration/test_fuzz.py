"""Bad input, generated: >= 10,000 hypothesis-made requests through a real Zenoh session.

Random bytes, truncated msgpack, wrong types, NaN / inf, huge (and lying)
arrays, unknown names, valid-but-extreme poses and clouds, both encodings,
on every key. Each request must get exactly one reply within the timeout:
an error reply with a known code and a message, or a success reply that is
sane (checked against brute force where the geometry allows). The daemon
must stay up, its memory bounded (VmRSS from /proc), and answer a valid
query correctly afterwards. Requests are pipelined (8 in flight) to keep the
run short. Also: bad scene files and bad point files are refused at start
with a message naming the file and what is wrong.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from integration.zutil import arm_points, env_points, pose_z, upload_basic
from scipy.spatial.distance import cdist

from clearance.proto import codec, keys
from clearance.proto.errors import CODES

pytestmark = pytest.mark.timeout(240)

N_REQUESTS = 10_000
BATCH = 50
IN_FLIGHT = 8  # < the distance queryable's ring (16): nothing is dropped for being stale
MAX_PAYLOAD_MIB = 1
RANGE_M = 1.0
FUZZ_CLOUDS = ("fz0", "fz1", "fz2")  # with "ghost", the only clouds the fuzzer may create (memory stays bounded)
MP = codec.MSGPACK
JS = codec.JSON


@dataclass(frozen=True)
class Req:
    """One generated request: key leaf, payload, encoding (None = none given), and what a success must satisfy."""

    kind: str  # label, for the tally
    leaf: str
    payload: bytes
    encoding: str | None
    check: tuple = ()  # ("distance", T_arm or None, margin) | ("put", name, sha) | ()


def _mp(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _arr(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a, "<f8")
    return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}


# ------------------------------------------------------------ strategies
floats_any = st.floats(allow_nan=True, allow_infinity=True, width=64)
weird_floats = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 0.0, -0.0, 1e-300])
junk = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | floats_any | st.text(max_size=12)
    | st.binary(max_size=24),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=8,
)
names = st.sampled_from(["arm", "env", "ghost", "fz0", "", "-bad", ".hidden", "x" * 65, "a b", "Ünï", "world", "arm\x00"])


@st.composite
def rigid(draw, extreme: bool) -> np.ndarray:
    """A proper rigid T (4, 4): a random rotation; translation normal or extreme."""
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    n = np.linalg.norm(q)
    q = np.array([0.0, 0.0, 0.0, 1.0]) if n < 1e-3 else q / n
    from clearance.proto.messages import quat_xyzw_to_matrix

    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(q)
    if extreme:
        mag = draw(st.sampled_from([1e-12, 0.0, 2.0, 1e3, 1e6, 1e12, 1e100, 1e300, 1.7e308]))
        T[:3, 3] = np.array(draw(st.lists(st.sampled_from([-1.0, 0.0, 1.0, 0.5]), min_size=3, max_size=3))) * mag
    else:
        T[:3, 3] = draw(st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3))
    return T


@st.composite
def distance_request(draw) -> Req:
    """A distance request: valid, valid-but-extreme, or one field broken."""
    T = draw(rigid(extreme=draw(st.booleans())))
    margin = draw(st.none() | st.sampled_from([0.0, 1e-9, 0.1, RANGE_M]))
    req: dict = {"poses": {"arm": {"T": _arr(T) if draw(st.booleans()) else T.ravel().tolist()}}}
    if margin is not None:
        req["margin_m"] = margin
    if draw(st.integers(0, 9)) == 0:
        req["exact"] = True
    if draw(st.integers(0, 19)) == 0:
        req["method"] = draw(st.sampled_from(["brute", "fcl", "paper", "fast"]))
    mode = draw(st.integers(0, 9))
    check: tuple = ("distance", T, margin, req.get("exact", False))
    if mode >= 5:  # break one thing
        check = ()
        what = draw(st.sampled_from(["field junk", "pose junk", "nan", "nonrigid", "pairs", "robot", "name",
                                     "quat", "lying array", "deep", "big q"]))
        if what == "field junk":
            req[draw(st.sampled_from(["poses", "margin_m", "exact", "method", "pairs", "robot", "q"]))] = draw(junk)
        elif what == "pose junk":
            req["poses"]["arm"] = draw(junk)
        elif what == "nan":
            bad = T.ravel().tolist()
            bad[draw(st.integers(0, 15))] = draw(weird_floats)
            req["poses"]["arm"] = {"T": bad}
            if draw(st.booleans()):
                req["margin_m"] = draw(weird_floats)
        elif what == "nonrigid":
            M = T.copy()
            M[draw(st.integers(0, 3)), draw(st.integers(0, 3))] += draw(st.sampled_from([1e-5, 1.0, -2.0, 1e9]))
            req["poses"]["arm"] = {"T": M.ravel().tolist()}
        elif what == "pairs":
            req["pairs"] = draw(st.lists(st.lists(names, min_size=0, max_size=3), max_size=3))
        elif what == "robot":
            req["robot"] = draw(names)
            req["q"] = draw(st.lists(floats_any, max_size=6))
        elif what == "name":
            req["poses"] = {draw(names): {"T": T.ravel().tolist()}}
        elif what == "quat":
            req["poses"]["arm"] = {"quat_xyzw": draw(st.lists(floats_any | weird_floats, max_size=5)),
                                   "t": draw(st.lists(floats_any, max_size=4))}
        elif what == "lying array":
            shape = draw(st.sampled_from([[4, 4], [10**9, 3], [2**62, 2**62], [-1, 16], [16], [0], [4, 4, 1]]))
            req["poses"]["arm"] = {"T": {"dtype": draw(st.sampled_from(["<f8", "<f4", "<i8", ">f8", "|O", "V"])),
                                         "shape": shape, "data": draw(st.binary(max_size=200))}}
        elif what == "deep":  # nested lists, deeper than msgpack's packer would go: raw bytes
            depth = draw(st.integers(50, 5000))
            head = _mp({"poses": {"arm": {"T": None}}})[:-1]  # ends with the nil of T
            return Req("distance (bad)", "distance", head + b"\x91" * depth + b"\xc0", MP, ())
        else:
            req["robot"] = "crane"
            req["q"] = {"dtype": "<f8", "shape": [2**40], "data": b""}
    enc = draw(st.sampled_from([MP, MP, MP, JS, None]))
    if enc == JS:
        try:
            payload = codec.dumps(_jsonable(req), JS)
        except Exception:
            enc, payload = MP, _mp(req)
    else:
        payload = _mp(req)
    return Req("distance" + ("" if check else " (bad)"), "distance", payload, enc, check)


def _jsonable(v):
    if isinstance(v, dict):
        if set(v) == {"dtype", "shape", "data"} and isinstance(v["data"], bytes):
            try:
                return np.frombuffer(v["data"], v["dtype"]).reshape(v["shape"]).tolist()
            except Exception:
                return v["shape"]
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, bytes):
        return v.decode("latin-1")
    return v


@st.composite
def cloud_request(draw) -> Req:
    """A cloud op on a fuzz cloud (put with sane or extreme points, get, delete) or a broken one."""
    name = draw(st.sampled_from(FUZZ_CLOUDS + ("ghost", "Ünï", "x" * 65, "-x")))
    op = draw(st.sampled_from(["put", "put", "get", "delete", "bogus"]))
    req: dict = {"op": op}
    check: tuple = ()
    if op == "put":
        n = draw(st.sampled_from([1, 3, 50, 500]))
        seed = draw(st.integers(0, 2**16))
        scale = draw(st.sampled_from([1.0, 1.0, 1e-9, 1e6, 1e150, 1e300]))
        pts = np.random.default_rng(seed).uniform(-1, 1, (n, 3)) * scale
        req["points"] = _arr(pts) if draw(st.booleans()) else pts.tolist()
        if draw(st.booleans()):
            req["frame"] = draw(st.sampled_from(["world", "arm", "fzframe", "", "bad frame"]))
        if name in FUZZ_CLOUDS and draw(st.booleans()):
            req["pairs"] = [{"a": name, "b": "env", "margin_m": draw(st.sampled_from([0.1, RANGE_M, 2.0, -1.0]))}]
        if name in FUZZ_CLOUDS and req.get("frame", "world") in ("world", "arm", "fzframe"):
            from clearance.server.service.store import points_sha256

            check = ("put", name, points_sha256(pts))
        mode = draw(st.integers(0, 5))
        if mode >= 3:
            check = ()
            what = draw(st.sampled_from(["nan", "shape", "junk", "huge", "lying", "empty"]))
            if what == "nan":
                bad = pts.copy()
                bad.flat[draw(st.integers(0, bad.size - 1))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
                req["points"] = _arr(bad)
            elif what == "shape":
                req["points"] = _arr(pts.reshape(-1)[: max(1, pts.size - 1)].reshape(-1, 1))
            elif what == "junk":
                req[draw(st.sampled_from(["points", "frame", "pairs", "op"]))] = draw(junk)
            elif what == "huge":  # over the payload limit
                req["points"] = {"dtype": "<f8", "shape": [50_000, 3], "data": bytes(1_200_000)}
            elif what == "lying":
                req["points"] = {"dtype": "<f8", "shape": [10**12, 3], "data": b"\x00" * 24}
            else:
                req["points"] = {"dtype": "<f8", "shape": [0, 3], "data": b""}
    return Req("cloud " + op + ("" if check else " (bad)"), f"cloud/{name}", _mp(req), MP, check)


@st.composite
def garbage(draw) -> Req:
    leaf = draw(st.sampled_from(["distance", "cloud/fz0", "objects", "stats"]))
    how = draw(st.sampled_from(["bytes", "truncated", "json", "not a map", "huge"]))
    enc = draw(st.sampled_from([None, MP, JS, "text/plain", "application/octet-stream", "zenoh/bytes"]))
    if how == "bytes":
        payload = draw(st.binary(max_size=300))
    elif how == "truncated":
        full = _mp({"poses": {"arm": {"T": _arr(np.eye(4))}}, "margin_m": 0.1, "op": "put",
                    "points": _arr(np.ones((20, 3)))})
        payload = full[: draw(st.integers(0, len(full) - 1))]
        enc = draw(st.sampled_from([None, MP]))
    elif how == "json":
        payload = draw(st.sampled_from([b"{", b"[]", b"null", b'{"poses": NaN}', b'{"poses": {"arm": {"T": [Infinity]}}}',
                                        b'{"a": 1e999}', b'"x"', b'{"poses": {}}' + b" " * 10, b"\xff\xfe{}"]))
        enc = JS
    elif how == "not a map":
        payload = _mp(draw(junk))
    else:
        payload = os.urandom(draw(st.sampled_from([1024 * 1024 + 1, 2 * 1024 * 1024])))
    return Req(f"garbage {how}", leaf, payload, enc, ())


requests = st.one_of(distance_request(), distance_request(), cloud_request(), garbage())


# ------------------------------------------------------------ checking
class Checker:
    """Sends batches pipelined, checks every reply, tallies."""

    def __init__(self, session, scene: str) -> None:
        self.session = session
        self.prefix = keys.prefix(scene)
        self.arm = arm_points()
        self.env = env_points()
        self.tally: Counter[str] = Counter()
        self.codes: Counter[str] = Counter()
        self.n = 0
        self.rtt: list[float] = []
        self.oracle = 0  # success replies checked against brute force
        self.extreme_ok = 0  # success replies to poses translated >= 10 m (checked for sanity only)

    def send(self, batch: list[Req]) -> None:
        pending: deque = deque()
        for r in batch:
            if len(pending) >= IN_FLIGHT:
                self._finish(*pending.popleft())
            kw = {"encoding": r.encoding} if r.encoding else {}
            pending.append((r, time.perf_counter(),
                            self.session.get(f"{self.prefix}/{r.leaf}", payload=r.payload, timeout=10.0, **kw)))
        while pending:
            self._finish(*pending.popleft())

    def _finish(self, r: Req, t0: float, handler) -> None:
        replies = list(handler)
        self.rtt.append(time.perf_counter() - t0)
        self.n += 1
        self.tally[r.kind] += 1
        assert len(replies) == 1, f"{r.kind}: expected one reply, got {len(replies)} (payload {r.payload[:80]!r})"
        rep = replies[0]
        if rep.err is not None:
            raw = rep.err.payload.to_bytes()
            assert raw != b"Timeout", f"{r.kind}: no reply within the timeout"
            body = codec.loads(raw, codec.format_of(rep.err.encoding))
            assert body["code"] in CODES and body["code"] != "internal", f"{r.kind}: {body}"
            assert isinstance(body["message"], str) and body["message"], body
            self.codes[body["code"]] += 1
            return
        self.codes["ok"] += 1
        fmt = codec.format_of(r.encoding)
        data = rep.ok.payload.to_bytes()
        if r.leaf == "distance":
            self._check_distance(r, data, fmt)
        elif r.leaf.startswith("cloud/"):
            from clearance.proto.messages import CloudReply

            rep_ = CloudReply.decode(data, fmt)
            if r.check and r.check[0] == "put":
                assert rep_.cloud is not None and rep_.cloud.sha256 == r.check[2], r.kind
        else:
            assert isinstance(codec.loads(data, fmt), dict)

    def _check_distance(self, r: Req, data: bytes, fmt: str) -> None:
        from clearance.proto.messages import DistanceReply

        rep = DistanceReply.decode(data, fmt)
        for p in rep.pairs:
            d = p.distance_m
            assert d >= 0.0 and not math.isnan(d), f"{r.kind}: distance {d}"
            if math.isfinite(d):
                assert np.isfinite(p.point_a_world).all() and np.isfinite(p.point_b_world).all(), p
                gap = float(np.linalg.norm(p.point_a_world - p.point_b_world))
                scale = max(1.0, float(np.abs(p.point_a_world).max()))
                assert abs(gap - d) <= 1e-9 * scale + 1e-9, f"{r.kind}: |a - b| = {gap} != distance {d}"
                assert p.within_margin == (d <= p.margin_m)
            else:
                assert p.lower_bound_m >= 0.0 and not p.within_margin
        finite = [p.distance_m for p in rep.pairs]
        assert rep.min_distance_m == (min(finite) if finite else math.inf)
        if r.check and r.check[0] == "distance" and "arm" in (self._pair_names(rep)):
            _, T, margin, exact = r.check
            got = next(p for p in rep.pairs if {p.a, p.b} == {"arm", "env"}).distance_m
            t = T[:3, 3]
            if np.abs(t).max() >= 10.0:  # far out: env is within 1 m of the origin, the arm within 0.3 m of t
                self.extreme_ok += 1
                if exact:
                    assert np.linalg.norm(t) - 2.0 <= got <= np.linalg.norm(t) + 2.0, f"{r.kind}: {got} at |t| {t}"
                else:
                    assert math.isinf(got), f"{r.kind}: {got} for an arm at {t}, beyond the range"
            else:  # brute force as the oracle
                self.oracle += 1
                pts = self.arm @ T[:3, :3].T + t
                want = float(np.sqrt(cdist(pts, self.env, "sqeuclidean").min()))
                if exact or want <= RANGE_M - 1e-9:
                    assert got == pytest.approx(want, rel=1e-9, abs=1e-9), f"{r.kind}: {got} vs brute {want}"
                elif want > RANGE_M + 1e-9:
                    assert math.isinf(got), f"{r.kind}: {got}, brute {want} beyond the range"

    @staticmethod
    def _pair_names(rep) -> set:
        return {n for p in rep.pairs for n in (p.a, p.b)}


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def test_fuzz_10k_requests_through_zenoh(daemon_factory, client_factory):
    d = daemon_factory("--empty", "--max-payload-mib", str(MAX_PAYLOAD_MIB), "--range-m", str(RANGE_M))
    c = client_factory(d)
    upload_basic(c)
    good_before = c.distance({"arm": pose_z(0.3)})
    chk = Checker(c.session, d.scene)

    @settings(max_examples=10, deadline=None, database=None, derandomize=True, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(st.lists(requests, min_size=BATCH, max_size=BATCH))
    def warm(batch):
        chk.send(batch)

    warm()  # the allocator's working set, the indexes of the fuzz clouds, the slow lane...
    rss0 = _rss_kib(d.proc.pid)
    n0 = chk.n
    t0 = time.perf_counter()

    # No shrinking: a batch of 50 through a live server shrinks for minutes; the
    # failing request is in the assertion message instead.
    @settings(max_examples=N_REQUESTS // BATCH, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck), print_blob=True)
    @given(st.lists(requests, min_size=BATCH, max_size=BATCH))
    def fuzz(batch):
        chk.send(batch)
        assert d.alive, d.log()[-3000:]

    fuzz()
    wall = time.perf_counter() - t0
    rss1 = _rss_kib(d.proc.pid)
    n = chk.n - n0
    rtt = np.array(chk.rtt[n0:])
    print(f"\nfuzz: {n} requests in {wall:.1f} s ({n / wall:.0f}/s, {IN_FLIGHT} in flight), reply p50 "
          f"{np.median(rtt) * 1e3:.2f} ms, max {rtt.max() * 1e3:.1f} ms; daemon RSS {rss0 / 1024:.1f} -> "
          f"{rss1 / 1024:.1f} MiB; {chk.oracle} successes checked against brute force, {chk.extreme_ok} with "
          f"extreme poses checked for sanity\n  kinds: {dict(sorted(chk.tally.items()))}\n  replies: {dict(chk.codes)}")
    assert n >= N_REQUESTS
    assert d.alive
    assert rss1 - rss0 < 64 * 1024, f"daemon RSS grew {rss0} -> {rss1} KiB"
    # still serving, and right
    for x in c.objects().clouds:  # the fuzz clouds ("ghost" too, if put) and their pairs would change the reply
        if x.name not in ("env", "arm"):
            c.delete_cloud(x.name)
    assert {x.name for x in c.objects().clouds} == {"env", "arm"}
    after = c.distance({"arm": pose_z(0.3)})
    assert after.pair("arm", "env").distance_m == good_before.pair("arm", "env").distance_m
    want = float(np.sqrt(cdist(arm_points() + [0, 0, 0.3], env_points(), "sqeuclidean").min()))
    assert after.pair("arm", "env").distance_m == pytest.approx(want, abs=1e-12)
    assert "Traceback" not in d.log()


# ------------------------------------------------------------ bad files at start
def _serve(args: list[str], timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    from integration.conftest import free_port

    return subprocess.run([sys.executable, "-m", "clearance.client.cli", "serve", "--listen",
                           f"tcp/127.0.0.1:{free_port()}", *args], capture_output=True, text=True, timeout=timeout_s)


SCENE_HEAD = 'name = "bad"\nrange_m = 1.0\n'


def _bad_scenes(tmp) -> list[tuple[str, str, list[str]]]:
    """(label, scene path, fragments the error must contain)."""
    out = []

    def scene(label: str, text: str, *frag: str) -> None:
        p = tmp / f"{label.replace(' ', '_')}.toml"
        p.write_text(text)
        out.append((label, str(p), [p.name, *frag]))

    out.append(("missing file", str(tmp / "nope.toml"), ["nope.toml", "no such scene file"]))
    scene("not toml", "name = [unclosed\n", "not valid TOML")
    scene("binary", "\x00\x01\x02 garbage", "not valid TOML")
    scene("bad name", 'name = "has space"\n[clouds.a]\nfile = "a.npy"\n', "name")
    scene("no clouds", SCENE_HEAD, "clouds")
    scene("unknown generator", SCENE_HEAD + '[clouds.a]\ngenerate = "magic"\n', "clouds.a", "magic")
    scene("missing point file", SCENE_HEAD + '[clouds.a]\nfile = "missing.npy"\n', "clouds.a.file", "missing.npy",
          "no such file")
    np.save(tmp / "nan.npy", np.array([[0.0, 0.0, np.nan]]))
    scene("NaN point file", SCENE_HEAD + '[clouds.a]\nfile = "nan.npy"\n', "nan.npy", "finite")
    np.save(tmp / "flat.npy", np.zeros((5, 2)))
    scene("wrong shape point file", SCENE_HEAD + '[clouds.a]\nfile = "flat.npy"\n', "flat.npy", "(n, 3)")
    (tmp / "junk.npy").write_bytes(b"\x93NUMPY garbage that is not an array")
    scene("corrupt point file", SCENE_HEAD + '[clouds.a]\nfile = "junk.npy"\n', "junk.npy", "cannot read")
    np.save(tmp / "objs.npy", np.array([object()], dtype=object), allow_pickle=True)
    scene("pickled point file", SCENE_HEAD + '[clouds.a]\nfile = "objs.npy"\n', "objs.npy")
    (tmp / "junk.stl").write_bytes(b"solid x\n this is not an stl at all \x00\xff")
    scene("corrupt mesh file", SCENE_HEAD + '[clouds.a]\nfile = "junk.stl"\npoints = 100\n', "junk.stl")
    (tmp / "a.xyz").write_text("1 2 3\n")
    scene("unsupported point file", SCENE_HEAD + '[clouds.a]\nfile = "a.xyz"\n', "a.xyz", "expected a file ending")
    np.save(tmp / "ok.npy", np.zeros((4, 3)))
    scene("bad pair", SCENE_HEAD + '[clouds.a]\nfile = "ok.npy"\n[[pairs]]\na = "a"\nb = "zz"\nmargin_m = 0.1\n',
          "pairs", "zz")
    scene("margin over range", SCENE_HEAD + '[clouds.a]\nfile = "ok.npy"\n[clouds.b]\nfile = "ok.npy"\n'
          '[[pairs]]\na = "a"\nb = "b"\nmargin_m = 5.0\n', "margin_m", "range_m")
    return out


def test_bad_scene_and_point_files_are_refused_at_start(tmp_path):
    failures = []
    for label, path, frags in _bad_scenes(tmp_path):
        r = _serve(["--scene", path])
        err = r.stderr
        if r.returncode == 0 or "cannot start" not in err or not all(f in err for f in frags) or "Traceback" in err:
            failures.append(f"{label}: rc {r.returncode}, expected {frags} in:\n{err[-800:]}")
    assert not failures, "\n\n".join(failures)
