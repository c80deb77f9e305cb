"""Frames mounted on a robot link (server/scan/mounts.py): parsing, refusals, poses against pinocchio."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from clearance.proto.errors import InvalidInput
from clearance.server.model.kinematics import DEFAULT_CRANE
from clearance.server.scan.mounts import LinkFrames, parse_frame_link
from clearance.server.scene import load_scene, resolve_scene_path


@pytest.fixture(scope="module")
def arm():
    return load_scene(resolve_scene_path("iiwa_table")).robots["iiwa"]


def test_a_frame_link_parses_into_its_link_and_pose():
    q = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_quat()
    fl = parse_frame_link("wrist=iiwa_link_7:0.1,-0.2,0.3," + ",".join(map(str, q)))
    assert (fl.frame_id, fl.link) == ("wrist", "iiwa_link_7")
    np.testing.assert_allclose(fl.T_link_frame[:3, 3], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(fl.T_link_frame[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)
    assert np.array_equal(parse_frame_link("f=l:1,2,3").T_link_frame[:3, :3], np.eye(3))


@pytest.mark.parametrize("text,match", [
    ("wrist", "expected FRAME=LINK:x,y,z"), ("wrist=iiwa_link_7", "expected FRAME=LINK:x,y,z"),
    ("=iiwa_link_7:0,0,0", "expected FRAME=LINK"), ("wrist=:0,0,0", "expected FRAME=LINK"),
    ("wrist=iiwa_link_7:0,0", "expected 3 or 7"), ("wrist=iiwa_link_7:0,0,0,0,0,0,2", "unit quaternion"),
])
def test_bad_frame_links_say_what_was_expected(text, match):
    with pytest.raises(InvalidInput, match=match):
        parse_frame_link(text)


def test_a_link_the_robot_lacks_or_a_frame_placed_twice_is_refused(arm):
    with pytest.raises(InvalidInput, match=r"robot 'iiwa' has no link 'link_9'; its links: .*iiwa_link_ee"):
        LinkFrames.parse(arm, ["cam=link_9:0,0,0"])
    with pytest.raises(InvalidInput, match="placed twice"):
        LinkFrames.parse(arm, ["cam=iiwa_link_7:0,0,0"], taken=("cam",))
    with pytest.raises(InvalidInput, match="placed twice"):
        LinkFrames.parse(arm, ["cam=iiwa_link_7:0,0,0", "cam=iiwa_link_6:0,0,0"])
    with pytest.raises(InvalidInput, match="has no link 'iiwa_link_7'"):
        LinkFrames.parse(DEFAULT_CRANE, ["cam=iiwa_link_7:0,0,0"])
    assert "cam" in LinkFrames.parse(DEFAULT_CRANE, [f"cam={DEFAULT_CRANE.link_names[-1]}:0,0,0.1"])


def test_a_mounted_frame_is_its_links_pose_times_the_mount_as_pinocchio_has_the_link(arm):
    from urdf_oracles import pinocchio_frames

    q = Rotation.from_euler("z", 25, degrees=True).as_quat()
    mounts = LinkFrames.parse(arm, ["cam=iiwa_link_7:0.05,0,0.04," + ",".join(map(str, q)),
                                    "ee=iiwa_link_ee:0,0,0"])  # a link without geometry
    rng = np.random.default_rng(2)
    Q = rng.uniform(arm.tree.lower, arm.tree.upper, (6, arm.dof))
    F = pinocchio_frames(arm.robot.path, arm.tree, Q)
    for frame, link in (("cam", "iiwa_link_7"), ("/ee", "iiwa_link_ee")):  # a leading slash as tf2's old drivers
        want = F[:, arm.tree.link_index(link)] @ mounts.frames[frame.lstrip("/")].T_link_frame
        np.testing.assert_allclose(mounts.T_world(frame, Q), want, atol=1e-12)
    assert mounts.T_world("cam", Q[0]).shape == (1, 4, 4)
