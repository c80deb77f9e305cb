"""The walking person seen only through a simulated depth camera, end to end over real Zenoh at a small size.

Real processes on loopback: `clearance serve` (iiwa_table), `clearance sim --robot iiwa` (the arm moving under this
test's joint velocity commands), `clearance camera-sim` (160 x 120 depth frames at 3 Hz of the scene, the arm at the
simulator's state and a seeded person walking past; ROS 2 Image + CameraInfo + JointState over rmw_zenoh) and
`clearance ros2` (the depth topic, the arm's self-filter at each frame's stamp, no crop, no spacing). Oracles: the
person's own model (the same seed and start time, rebuilt here) at the frame's stamp, the arm's joints from this
test's own record of the simulator's states, python-fcl for the arm's true surface.
"""
from __future__ import annotations

import json
import re
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")

from clearance.controller.arm_scene import load_arm, resolve_scene  # noqa: E402
from clearance.controller.experiment.demo import Proc, free_port  # noqa: E402
from clearance.controller.sim.camera import EYE_M, TARGET_M  # noqa: E402
from clearance.controller.sim.person import walk_in_and_out  # noqa: E402
from clearance.proto import control  # noqa: E402
from clearance.server.scene import scene_table  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]  # four processes' start-up and a person's walk: ~1.5 min

SEED = 0  # this path passes the arm behind its base, in the camera's view
NOISE_M = 0.01


def _wait(pred, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def frame_pose() -> str:
    from scipy.spatial.transform import Rotation

    from clearance.server.scan.depth_render import look_at

    T = look_at(EYE_M, TARGET_M)
    return "camera_depth_optical_frame=" + ",".join(
        f"{v:.17g}" for v in [*T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_quat()])


def person_distance(person, t_s, pts):
    """(n,) each point's distance to the person's true surface (cylinder body, sphere head) at t_s; inf within 5 cm
    of the floor (the floor where the person stood a frame before would fit their feet)."""
    body, head = person.poses(t_s)
    c = body[:3, 3]
    rho = np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])
    dz = np.abs(pts[:, 2] - c[2]) - 0.5 * person.shoulder_m
    dr = rho - person.body_radius_m
    d_body = np.where((dr <= 0) & (dz <= 0), np.maximum(dr, dz), np.hypot(np.maximum(dr, 0), np.maximum(dz, 0)))
    d_head = np.linalg.norm(pts - head[:3, 3], axis=1) - person.head_radius_m
    d = np.minimum(np.abs(d_body), np.abs(d_head))
    return np.where(pts[:, 2] < person.floor_z_m + 0.05, np.inf, d)


def arm_shapes(setup):
    """The arm's true collision shapes: [(link, fcl geometry, T_link_shape)] of its URDF (sim/arm_truth.py's)."""
    from clearance.controller.sim.arm_truth import geometry_shapes
    from clearance.server.model.urdf import load_urdf

    model = load_urdf(setup.urdf_path, package_paths=setup.package_paths)
    return [(link.name, g, T) for link in model.links for geom in (link.collisions or link.visuals)
            for g, T in geometry_shapes(geom, model.path)]


def arm_distance(setup, shapes, q, pts):
    """(n,) each point's distance to the arm's true collision shapes at q (python-fcl, a point as a 1 um sphere)."""
    import fcl

    P = setup.kin.link_poses(q)
    objs = []
    for link, g, T in shapes:
        F = P[link] @ T
        objs.append(fcl.CollisionObject(g, fcl.Transform(np.ascontiguousarray(F[:3, :3]), F[:3, 3].copy())))
    req = fcl.DistanceRequest()
    out = np.empty(len(pts))
    for i, p in enumerate(pts):
        dot = fcl.CollisionObject(fcl.Sphere(1e-6), fcl.Transform(np.eye(3), np.asarray(p, float)))
        out[i] = min(fcl.distance(dot, o, req, fcl.DistanceResult()) for o in objs)
    return out


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    import zenoh

    from clearance.proto.config import TransportConfig, zenoh_config

    tmp = tmp_path_factory.mktemp("person")
    path = resolve_scene("iiwa_table")
    setup = load_arm(scene_table(path), "iiwa", path, with_self_pairs=False)
    ep = {k: f"tcp/127.0.0.1:{free_port()}" for k in ("server", "ros", "camera", "test")}
    py = sys.executable
    scene = ["--scene", path, "--scene-name", setup.scene_name]
    truth_path = tmp / "truth.jsonl"
    procs = {
        "server": Proc("server", [py, "-m", "clearance.client.cli", "serve", "--listen", ep["server"], *scene],
                       tmp / "server.log"),
        "sim": Proc("sim", [py, "-m", "clearance.client.cli", "sim", "--connect", ep["server"], "--connect", ep["test"],
                            "--connect", ep["camera"], *scene, "--robot", "iiwa", "--no-truth"], tmp / "sim.log"),
        "camera": Proc("camera", [py, "-m", "clearance.client.cli", "camera-sim", "--listen", ep["camera"],
                                  "--ros-connect", ep["ros"], *scene, "--width", "160", "--rate-hz", "3",
                                  "--seed", str(SEED), "--person-delay-s", "3", "--truth-out", str(truth_path)],
                       tmp / "camera.log"),
        "bridge": Proc("bridge", [py, "-m", "clearance.client.cli", "ros2", "--connect", ep["server"], *scene,
                                  "--ros-listen", ep["ros"], "--robot", "iiwa", "--cloud-topic", "",
                                  "--depth-topic", "/camera/depth/image_rect_raw", "--frame-pose", frame_pose(),
                                  "--no-crop", "--spacing-m", "0", "--self-padding-m", "0.03", "--pairs-like", "table",
                                  "--stats-out", str(tmp / "bridge.json")], tmp / "bridge.log"),
    }
    states: list[tuple[float, np.ndarray]] = []
    session = None
    stop = threading.Event()
    try:
        procs["server"].start().wait_for_log("listening on", 90)
        procs["bridge"].start()
        procs["camera"].start().wait_for_log("waiting for the simulator's state", 90)
        procs["bridge"].wait_for_log("; ready", 90)
        tc = TransportConfig(listen=(ep["test"],), connect=(ep["server"],))
        session = zenoh.open(zenoh_config(tc, role="client"))
        key = lambda leaf: control.crane_key(setup.scene_name, "iiwa", leaf)  # noqa: E731

        def on_state(s):
            st = control.JointState.decode(s.payload.to_bytes())
            states.append((st.stamp_s, np.asarray(st.q)))

        sub = session.declare_subscriber(key(control.STATE), on_state)
        pub = session.declare_publisher(key(control.COMMAND))
        procs["sim"].start()

        def drive():  # every joint a slow sine: the arm moves all along (0.3 rad/s at most)
            seq, w = 0, 2 * np.pi / 6.0
            while not stop.wait(0.01):
                seq += 1
                qdot = 0.3 * np.sin(w * time.monotonic() + np.arange(7))
                pub.put(control.JointCommand(seq, time.monotonic(), tuple(qdot.tolist())).encode())

        threading.Thread(target=drive, daemon=True).start()
        procs["camera"].wait_for_log("the person starts walking at", 90)
        t0 = float(re.search(r"t0 ([0-9.]+) unix s", procs["camera"].log()).group(1))
        layers = poll_layer(ep["server"], setup.scene_name, t0, stop)
        yield {"setup": setup, "states": states, "truth": truth_path, "procs": procs, "t0": t0, "layers": layers,
               "endpoint": ep["server"]}
        stop.set()
        sub.undeclare()
        pub.undeclare()
    finally:
        stop.set()
        for name in ("camera", "bridge", "sim", "server"):
            procs[name].stop()
        if session is not None:
            session.close()


def poll_layer(endpoint, scene, t0, stop):
    """Snapshots (version, points) of the server's camera layer, every 0.1 s, from 1 s before the person starts."""
    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig

    out: list[tuple[int, np.ndarray]] = []

    def loop():
        with Client.open(TransportConfig.client(endpoint), scene=scene) as c:
            while not stop.wait(0.1):
                if time.time() < t0 - 1.0:
                    continue
                info = next((o for o in c.objects().clouds if o.name == "camera"), None)
                if info is not None and (not out or info.version != out[-1][0]):
                    out.append((info.version, c.get_cloud("camera")[1]))

    threading.Thread(target=loop, daemon=True).start()
    return out


def _records(path):
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except FileNotFoundError:
        return []


def test_the_servers_layer_holds_the_persons_sensed_points_not_the_arms_own_at_the_frames_stamp(rig):
    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig

    person = walk_in_and_out(np.random.default_rng(SEED))
    _wait(lambda: any(r["t_s"] > person.end_s for r in _records(rig["truth"])), rig["t0"] + person.end_s - time.time()
          + 60, "the person's pass")
    recs = _records(rig["truth"])
    with Client.open(TransportConfig.client(rig["endpoint"]), scene=rig["setup"].scene_name) as c:
        names = [o.name for o in c.objects().clouds]
    assert "camera" in names and not any("person" in n for n in names)  # nothing of the person but the frames
    shapes, offset_s = arm_shapes(rig["setup"]), time.time() - time.monotonic()
    stamps = np.array([s for s, _ in rig["states"]])
    checked = 0
    for version, got in list(rig["layers"]):
        # the frame this layer is: the one whose person fits its points best (frames are 0.5 m of walking apart)
        fit = sorted(((int((person_distance(person, r["t_s"], got) < 3.5 * NOISE_M).sum()), i)
                      for i, r in enumerate(recs)), reverse=True)
        (n_person, i), (n_next, _) = fit[0], fit[1]
        rec = recs[i]
        # walking: at least half a frame period (3 Hz) after the start, where a frame differs from every earlier one
        # (a frame stamped at the start itself, 0.1 ms either side, is the standing person of the frames before it)
        walking = person.start_s + 0.5 / 3.0 < rec["t_s"] < person.end_s
        if not walking or rec.get("person_pixels", 0) < 200 or rec.get("arm_pixels", 0) < 100:
            continue  # the person standing (every frame alike), or not well in view, or the arm not in view
        checked += 1
        # the person's pixels, all there (but the 5 cm above the floor the fit leaves out: 3 % of their height)
        assert n_person >= 0.9 * rec["person_pixels"], (version, n_person, rec)
        assert n_next < 0.5 * n_person  # and at that frame's stamp: the person a frame earlier or later fits less
        # the arm's own points gone at the stamp: none within 1 cm of its true surface (fcl), its joints from this
        # test's own record of the simulator's states (the frame's stamp: the state's monotonic stamp, wall clock)
        t_mono = rec["stamp_ns"] * 1e-9 - offset_s
        k = int(np.argmin(np.abs(stamps - t_mono)))
        assert abs(stamps[k] - t_mono) < 0.004
        d_arm = arm_distance(rig["setup"], shapes, rig["states"][k][1], got)
        assert d_arm.min() > 0.01, (version, d_arm.min())
    assert checked >= 2, f"{checked} layers with the person and the arm in view of {len(rig['layers'])}"


def test_the_truth_records_the_persons_distance_to_the_arm_over_time(rig):
    recs = _records(rig["truth"])
    assert len(recs) > 10
    t = np.array([r["t_s"] for r in recs])
    d = np.array([r["moving_distance_m"] for r in recs])
    assert np.all(np.diff(t) > 0) and (np.array([r["distance_m"] for r in recs]) <= d + 1e-12).all()
    i = int(np.argmin(d))
    assert d[0] - d[i] > 2.0 and d[-1] - d[i] > 2.0  # the person came in toward the arm and left again
    assert d[i] < 1.5
