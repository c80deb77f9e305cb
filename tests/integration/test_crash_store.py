"""Nothing acknowledged is lost: SIGKILL the daemon while a client streams puts and deletes; after
the restart every change that got a success reply is there, with its checksum. Damaged files are
reported by name and skipped; leftovers of a write cut short are removed."""
from __future__ import annotations

import hashlib
import random
import signal
import threading

import numpy as np
import pytest
from integration.conftest import wait_for_server

from clearance.client.client import Client
from clearance.client.errors import ClientError
from clearance.server.service.store import CloudStore, points_sha256

pytestmark = pytest.mark.timeout(150)

NAMES = [f"c{i}" for i in range(6)]


def _points(rng: np.random.Generator) -> np.ndarray:
    n = int(rng.choice([50, 2000, 20_000, 60_000]))  # up to 1.4 MB: writes of different lengths
    return rng.uniform(-5, 5, (n, 3))


def _stream_until_killed(c: Client, rng: np.random.Generator, acked: dict, log: list) -> tuple[str, str | None] | None:
    """Put / delete until the server dies. ``acked``: name -> sha256 (None = deleted) of the last
    change with a success reply. Returns the change in flight when it died: (name, sha or None)."""
    while True:
        name = NAMES[int(rng.integers(len(NAMES)))]
        if name in acked and acked[name] is not None and rng.random() < 0.15:
            change = (name, None)
            try:
                c.delete_cloud(name, timeout_s=10.0)
            except ClientError:
                return change
        else:
            pts = _points(rng)
            change = (name, points_sha256(pts))
            try:
                info = c.put_cloud(name, pts, timeout_s=10.0)
            except ClientError:
                return change
            assert info.sha256 == change[1]
        acked[change[0]] = change[1]
        log.append(change)


def _check_store(c: Client, acked: dict, in_flight: tuple | None) -> tuple[int, bool]:
    """Every acknowledged change is on the restarted server. Returns (clouds checked, whether the
    change in flight at the kill, never acknowledged, was applied all the same)."""
    clouds = {x.name: x for x in c.objects().clouds}
    n = 0
    applied = False
    for name, sha in acked.items():
        allowed = {sha}
        if in_flight is not None and in_flight[0] == name:
            allowed.add(in_flight[1])  # the change in flight may or may not have been applied
        got = clouds[name].sha256 if name in clouds else None
        assert got in allowed, f"cloud {name!r}: expected sha256 in {allowed}, found {got}"
        applied |= in_flight is not None and in_flight[0] == name and got == in_flight[1] != sha
        if got is not None:
            info, pts = c.get_cloud(name)
            assert hashlib.sha256(np.ascontiguousarray(pts, "<f8").tobytes()).hexdigest() == got
            n += 1
    if in_flight is not None and in_flight[0] not in acked:  # a first put of a new name, in flight
        applied = in_flight[0] in clouds
    return n, applied


def test_sigkill_while_streaming_puts_loses_nothing_acknowledged(daemon_factory, tmp_path):
    store = tmp_path / "store"
    rng = np.random.default_rng(42)
    acked: dict[str, str | None] = {}
    changes: list = []
    port = None
    in_flight_applied, in_flight = 0, None
    for cycle in range(3):
        d = daemon_factory("--empty", "--store", str(store), **({"port": port} if port else {}))
        port = d.port
        with Client.open(d.transport(), scene=d.scene) as c:
            wait_for_server(c)
            if cycle:
                in_flight_applied += _check_store(c, acked, in_flight)[1]
                log = d.log()
                assert "skipping damaged file" not in log, log
                assert not list(store.glob(".*.tmp")), "unfinished writes left behind"
            before = len(changes)
            killer = threading.Timer(random.Random(cycle).uniform(0.6, 1.6), d.proc.send_signal, (signal.SIGKILL,))
            killer.start()
            in_flight = _stream_until_killed(c, rng, acked, changes)
            killer.join()
            d.proc.wait(10)
            assert d.proc.returncode == -signal.SIGKILL
            assert len(changes) > before  # the stream did run before the kill
    d = daemon_factory("--empty", "--store", str(store), port=port)
    with Client.open(d.transport(), scene=d.scene) as c:
        wait_for_server(c)
        n_checked, applied = _check_store(c, acked, in_flight)
        in_flight_applied += applied
    print(f"\n3 SIGKILLs during streamed puts/deletes: {len(changes)} acknowledged changes "
          f"({sum(1 for _, s in changes if s is None)} deletes), all present after each restart; "
          f"{n_checked} clouds checked at the end; the change in flight at a kill (no reply) was applied "
          f"{in_flight_applied} of 3 times")


def test_damage_is_detected_reported_and_skipped(tmp_path, daemon_factory):
    """Each kind of damage, one file each: the daemon starts, names each file and why, serves the rest."""
    store_dir = tmp_path / "store"
    s = CloudStore(store_dir)
    from clearance.server.service.store import StoredCloud

    rng = np.random.default_rng(0)
    good = rng.uniform(-1, 1, (500, 3))
    for name in ("good", "truncated", "header_flip", "points_flip", "empty", "tail_cut", "magic"):
        s.put(StoredCloud(name, "world", good if name == "good" else rng.uniform(-1, 1, (300, 3))))
    blob = (store_dir / "truncated.cloud").read_bytes()
    (store_dir / "truncated.cloud").write_bytes(blob[: len(blob) // 3])
    for name, where in (("header_flip", 60), ("points_flip", -17)):
        b = bytearray((store_dir / f"{name}.cloud").read_bytes())
        b[where] ^= 0x40
        (store_dir / f"{name}.cloud").write_bytes(bytes(b))
    (store_dir / "empty.cloud").write_bytes(b"")
    b = (store_dir / "tail_cut.cloud").read_bytes()
    (store_dir / "tail_cut.cloud").write_bytes(b[:-1])
    b = bytearray((store_dir / "magic.cloud").read_bytes())
    b[0] ^= 0x01
    (store_dir / "magic.cloud").write_bytes(bytes(b))
    (store_dir / ".good.cloud.12345.tmp").write_bytes(b"half a write")  # a crash mid-write
    d = daemon_factory("--empty", "--store", str(store_dir))
    with Client.open(d.transport(), scene=d.scene) as c:
        wait_for_server(c)
        assert [x.name for x in c.objects().clouds] == ["good"]
        assert c.get_cloud("good")[0].sha256 == points_sha256(good)
    log = d.log()
    for name in ("truncated", "header_flip", "points_flip", "empty", "tail_cut", "magic"):
        line = next((ln for ln in log.splitlines() if f"{name}.cloud" in ln and "skipping damaged" in ln), None)
        assert line is not None, f"{name}: not reported\n{log}"
        assert any(w in line for w in ("checksum", "magic", "truncated")), line
    assert "skipped 6 damaged files" in log
    assert "unfinished write" in log and not (store_dir / ".good.cloud.12345.tmp").exists()
    assert d.alive
