"""PointCloud2 decoding: every layout a driver may send, through real CDR, against numpy's structured dtypes; bad messages refused by cause."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from clearance.proto.errors import InvalidInput
from clearance.server.scan.pointcloud2 import CloudMessageError, FrameTable, parse_frame_pose, points_world, xyz_local

rosbags = pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_KILTED)
T = TS.types
PC2 = "sensor_msgs/msg/PointCloud2"
SIZES = {7: 4, 8: 8, 2: 1, 4: 2, 6: 4}


def cloud_msg(fields, height, width, point_step, row_step, data, *, big=False, frame="os_sensor", dense=False):
    """A PointCloud2 through a CDR round trip (the bytes a ROS driver would send)."""
    pf = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
    msg = T[PC2](header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=12, nanosec=34), frame_id=frame),
                 height=height, width=width, fields=pf, is_bigendian=big, point_step=point_step, row_step=row_step,
                 data=np.frombuffer(bytes(data), dtype=np.uint8), is_dense=dense)
    return TS.deserialize_cdr(bytes(TS.serialize_cdr(msg, PC2)), PC2)


def random_layout(rng):
    """Random fields (x, y, z among others, any order), offsets with padding, float32 / float64, byte order."""
    names = ["x", "y", "z"] + [f"extra{i}" for i in range(int(rng.integers(0, 4)))]
    rng.shuffle(names)
    big = bool(rng.integers(2))
    end = ">" if big else "<"
    fields, formats, offsets, off = [], [], [], 0
    for n in names:
        code = int(rng.choice([7, 8])) if n in "xyz" else int(rng.choice([2, 4, 6, 7]))
        off += int(rng.integers(0, 4))  # padding before the field
        fields.append((n, off, code, 1))
        formats.append(end + {7: "f4", 8: "f8", 2: "u1", 4: "u2", 6: "u4"}[code])
        offsets.append(off)
        off += SIZES[code]
    point_step = off + int(rng.integers(0, 8))
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    return fields, dt, big


def test_random_layouts_decode_exactly():
    rng = np.random.default_rng(11)
    for case in range(150):
        fields, dt, big = random_layout(rng)
        h, w = int(rng.integers(1, 6)), int(rng.integers(1, 40))
        pad = int(rng.integers(0, 3)) * int(rng.integers(0, 9))
        row_step = w * dt.itemsize + pad
        xyz = rng.normal(scale=20.0, size=(h, w, 3))
        nan = rng.random((h, w)) < 0.2
        rows = bytearray()
        for r in range(h):
            rec = np.zeros(w, dtype=dt)
            for k, c in enumerate("xyz"):
                v = xyz[r, :, k].copy()
                v[nan[r]] = np.nan
                rec[c] = v
            rows += rec.tobytes() + bytes(range(pad))
        msg = cloud_msg(fields, h, w, dt.itemsize, row_step, rows, big=big)
        if nan.all():
            with pytest.raises(CloudMessageError) as e:
                xyz_local(msg)
            assert e.value.cause == "empty"
            continue
        got, n_bad = xyz_local(msg)
        # What the message holds, in numpy's own reading of the dtype (float32 fields rounded as stored).
        want = np.stack([xyz[..., k].astype(dt[c].newbyteorder("=")) for k, c in enumerate("xyz")], axis=-1)
        want = want.reshape(-1, 3)[~nan.reshape(-1)].astype(np.float64)
        assert n_bad == int(nan.sum()), case
        assert got.dtype == np.float64 and np.array_equal(got, want), case


def xyz32(points, **kw):
    p = np.ascontiguousarray(points, dtype="<f4")
    return cloud_msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)], 1, len(p), 12, 12 * len(p), p.tobytes(), **kw)


@pytest.mark.parametrize("make,cause,says", [
    (lambda: cloud_msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("intensity", 8, 7, 1)], 1, 2, 12, 24, bytes(24)),
     "fields", "missing z"),
    (lambda: cloud_msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 3, 1)], 1, 2, 12, 24, bytes(24)),
     "fields", "got INT16"),
    (lambda: cloud_msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)], 1, 4, 12, 40, bytes(40)),
     "row_step", "row_step 40 is inconsistent"),
    (lambda: cloud_msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)], 2, 4, 12, 48, bytes(60)),
     "truncated", "expected height x row_step = 2 x 48 = 96 bytes, got 60"),
    (lambda: cloud_msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 8, 1)], 1, 2, 12, 24, bytes(24)),
     "layout", "point_step 12 is smaller"),
    (lambda: cloud_msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)], 1, 2, 12, 24, bytes(30)),
     "layout", "got 30"),
    (lambda: cloud_msg([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)], 0, 0, 12, 0, b""), "empty", "no points"),
    (lambda: xyz32(np.full((5, 3), np.nan)), "empty", "non-finite"),
])
def test_bad_messages_are_refused_by_cause(make, cause, says):
    with pytest.raises(CloudMessageError) as e:
        points_world(make(), FrameTable(poses={"os_sensor": np.eye(4)}))
    assert e.value.cause == cause and says in str(e.value)
    assert isinstance(e.value, InvalidInput)


def test_frames_place_the_points_and_unknown_ones_are_refused():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(50, 3)).astype(np.float32)
    R = Rotation.random(random_state=4)
    t = np.array([2.5, -1.0, 1.8])
    text = "os_sensor=" + ",".join(f"{v:.17g}" for v in [*t, *R.as_quat()])  # scipy's quaternions are x, y, z, w
    frames = FrameTable.parse([text, "cam=1,2,3"])
    got, _ = points_world(xyz32(p), frames)
    assert np.allclose(got, R.apply(p.astype(np.float64)) + t, atol=1e-12)
    got, _ = points_world(xyz32(p, frame="cam"), frames)
    assert np.allclose(got, p.astype(np.float64) + [1, 2, 3], atol=1e-12)
    got, _ = points_world(xyz32(p, frame="world"), frames)  # the world frame needs no pose
    assert np.array_equal(got, p.astype(np.float64))
    with pytest.raises(CloudMessageError) as e:
        points_world(xyz32(p, frame="velodyne"), frames)
    assert e.value.cause == "frame" and "'velodyne'" in str(e.value) and "cam" in str(e.value)
    with pytest.raises(CloudMessageError) as e:
        points_world(xyz32(p * 1e6, frame="world"), frames)
    assert e.value.cause == "coordinates"


@pytest.mark.parametrize("text,says", [("lidar", "FRAME=x,y,z"), ("lidar=1,2", "3 or 7"), ("lidar=1,2,3,0,0,0,2", "unit"),
                                       ("lidar=a,b,c", "numbers"), ("lidar=1,2,nan", "finite")])
def test_bad_frame_poses(text, says):
    with pytest.raises(InvalidInput) as e:
        parse_frame_pose(text)
    assert says in str(e.value)
    with pytest.raises(InvalidInput, match="twice"):
        FrameTable.parse(["a=1,2,3", "a=1,2,3"])
