"""pybullet as an oracle, run in a child process (pybullet segfaults on some bad URDFs, e.g. a link with two parents).

stdin: JSON {"urdf": path, "base_xyz": [3], "base_quat_xyzw": [4], "configs": [{joint name: value, ...}, ...]}
stdout: JSON {"links": {link name: [[x, y, z, qx, qy, qz, qw], ...per config]}, "base": name}

Every joint named in a config is reset to its value (mimic joints too: pybullet
ignores <mimic>); link frames are getLinkState's worldLinkFramePosition /
Orientation (indices 4 and 5, the URDF link frame, not the inertial frame).
"""
from __future__ import annotations

import json
import sys

import pybullet as p


def main() -> None:
    req = json.load(sys.stdin)
    p.connect(p.DIRECT)
    body = p.loadURDF(req["urdf"], req["base_xyz"], req["base_quat_xyzw"], useFixedBase=True)
    joints = {p.getJointInfo(body, i)[1].decode(): i for i in range(p.getNumJoints(body))}
    links = {p.getJointInfo(body, i)[12].decode(): i for i in range(p.getNumJoints(body))}
    out = {name: [] for name in links}
    for config in req["configs"]:
        for name, value in config.items():
            p.resetJointState(body, joints[name], float(value))
        for name, i in links.items():
            state = p.getLinkState(body, i, computeForwardKinematics=True)
            out[name].append(list(state[4]) + list(state[5]))
    json.dump({"links": out, "base": p.getBodyInfo(body)[0].decode()}, sys.stdout)


if __name__ == "__main__":
    main()
