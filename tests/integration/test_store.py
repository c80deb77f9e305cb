"""Nothing lost: clouds put at run time survive a restart; damaged store files are skipped, not fatal."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest
from integration.zutil import arm_points, env_points, pose_z, upload_basic

from clearance.proto.errors import StoreError
from clearance.proto.messages import Pair
from clearance.server.service.store import MAGIC, CloudStore, StoredCloud, points_sha256

pytestmark = pytest.mark.timeout(90)


def test_restart_finds_the_uploaded_clouds(daemon_factory, client_factory, tmp_path):
    store = tmp_path / "store"
    d = daemon_factory("--empty", "--store", str(store))
    c = client_factory(d)
    upload_basic(c)
    extra = np.random.default_rng(5).uniform(-1, 1, (777, 3))
    info = c.put_cloud("box", extra, pairs=[("arm", "box", 0.15)])
    assert info.sha256 == points_sha256(extra)
    c.put_cloud("tmp", [[9.0, 9.0, 9.0]])
    c.delete_cloud("tmp")
    before = c.objects()
    q_before = c.distance({"arm": pose_z(0.3)})
    c.close()
    assert d.stop() == 0

    d2 = daemon_factory("--empty", "--store", str(store), port=d.port)
    c2 = client_factory(d2)
    after = c2.objects()
    assert {(x.name, x.frame, x.n_points, x.sha256) for x in after.clouds} == {
        (x.name, x.frame, x.n_points, x.sha256) for x in before.clouds}
    assert {(p.a, p.b, p.margin_m) for p in after.pairs} == {(p.a, p.b, p.margin_m) for p in before.pairs}
    got_info, pts = c2.get_cloud("box")
    np.testing.assert_array_equal(pts, extra)
    assert got_info.sha256 == hashlib.sha256(extra.astype("<f8").tobytes()).hexdigest()
    np.testing.assert_array_equal(c2.get_cloud("arm")[1], arm_points())
    q_after = c2.distance({"arm": pose_z(0.3)})
    assert [(p.a, p.b, p.distance_m) for p in q_after.pairs] == [(p.a, p.b, p.distance_m) for p in q_before.pairs]
    assert "restored 3 clouds" in d2.log()


def test_damaged_store_files_are_reported_and_skipped(daemon_factory, client_factory, tmp_path):
    store = tmp_path / "store"
    d = daemon_factory("--empty", "--store", str(store))
    c = client_factory(d)
    upload_basic(c)
    c.put_cloud("truncated", env_points(500, seed=7))
    c.put_cloud("flipped", env_points(500, seed=8))
    c.close()
    assert d.stop() == 0
    p = store / "truncated.cloud"
    p.write_bytes(p.read_bytes()[:-100])
    p = store / "flipped.cloud"
    blob = bytearray(p.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    p.write_bytes(bytes(blob))
    (store / "junk.cloud").write_bytes(b"not a cloud file")

    d2 = daemon_factory("--empty", "--store", str(store), port=d.port)
    c2 = client_factory(d2)
    assert {x.name for x in c2.objects().clouds} == {"env", "arm"}
    assert c2.distance({"arm": pose_z(0.3)}).pairs
    log = d2.log()
    assert "skipping damaged file" in log and "truncated.cloud" in log and "flipped.cloud" in log
    assert "skipped 3 damaged files" in log


def test_a_damaged_magic_is_not_called_truncated_and_a_short_file_is(tmp_path):
    s = CloudStore(tmp_path)
    for name in ("flipped", "short", "other"):
        s.put(StoredCloud(name, "world", np.zeros((100, 3))))
    full = s.path("flipped").stat().st_size
    blob = bytearray(s.path("flipped").read_bytes())
    blob[3] ^= 0x01
    s.path("flipped").write_bytes(bytes(blob))
    s.path("short").write_bytes(MAGIC[:7])
    s.path("other").write_bytes(b"PK\x03\x04 a zip file, not a cloud")
    recs, bad = s.load_all()
    why = {p.stem: reason for p, reason in bad}
    assert recs == [] and set(why) == {"flipped", "short", "other"}
    assert why["flipped"].startswith("bad magic: byte 3 of the first") and f"{full} bytes" in why["flipped"]
    assert "truncated" not in why["flipped"]
    assert why["short"] == f"truncated to 7 bytes (shorter than its {len(MAGIC)}-byte magic)"
    assert why["other"].startswith("bad magic: byte 0 of the first")


def test_store_unit(tmp_path):
    s = CloudStore(tmp_path)
    pts = np.arange(12, dtype=float).reshape(4, 3)
    s.put(StoredCloud("a", "world", pts, (Pair("a", "b", 0.1),)))
    s.put(StoredCloud("a", "arm", pts * 2))  # atomic replace
    recs, bad = s.load_all()
    assert bad == [] and len(recs) == 1 and recs[0].frame == "arm"
    np.testing.assert_array_equal(recs[0].points_local, pts * 2)
    assert not list(tmp_path.glob(".*tmp"))  # no temp files left
    s.delete("a", tombstone=True)
    recs, _ = s.load_all()
    assert recs[0].deleted
    s.delete("a")
    assert s.load_all() == ([], [])
    (tmp_path / "x.cloud").write_bytes(MAGIC + b"\x00" * 10)
    assert len(s.load_all()[1]) == 1
    ro = CloudStore(tmp_path / "ro")
    (tmp_path / "ro").chmod(0o500)
    try:
        import os

        if os.geteuid() != 0:  # root ignores permissions
            with pytest.raises(StoreError):
                ro.put(StoredCloud("a", "world", pts))
    finally:
        (tmp_path / "ro").chmod(0o700)
