"""The digest of a distance request's inputs: what a reply says it answered (``inputs_sha256``).

A reply to a request with a ``request_id`` carries ``inputs_sha256``, the hex
sha256 of the inputs as the server decoded them, so a client can check that the
answer is for its question (not a replayed or crossed reply). The bytes hashed
are, in this order (every number little-endian; names are ASCII and never hold a
NUL, so the sequence reads one way only):

1. when the request names a robot: ``b"robot\\0" + <robot> + b"\\0"``;
2. when it carries ``q``: as a vector, ``b"q\\0"`` + its length (uint32) + the
   values (float64, in the order sent); as a map joint name -> value,
   ``b"qmap\\0"`` + its length (uint32) + for each joint in sorted name order
   ``<name> + b"\\0"`` + the value (float64);
3. for every pose of ``poses``, in sorted name order: ``b"pose\\0" + <name> +
   b"\\0"`` + ``T_world_<name>`` as 16 float64, row-major (a quaternion pose
   after its conversion to a matrix, proto.messages.Pose).

The request id and the joint state's stamp are not hashed: they travel back as
they came (``request_id``, ``state_stamp_s``). The server's compiled hot path
(server/native/wire.c) writes the same bytes; tests hold them equal.
"""
from __future__ import annotations

import hashlib
import struct
from typing import Any, Mapping

import numpy as np


def inputs_bytes(robot: str | None, q: Any, poses: Mapping[str, np.ndarray]) -> bytes:
    """The canonical bytes of a request's inputs (module docstring).

    robot : the robot's name or None. q : None, a (dof,) float vector, or a map joint name -> float.
    poses : name -> T_world_<name>, (4, 4) float64.
    """
    parts: list[bytes] = []
    if robot is not None:
        parts += [b"robot\0", robot.encode(), b"\0"]
    if isinstance(q, Mapping):
        parts += [b"qmap\0", struct.pack("<I", len(q))]
        for name in sorted(q):
            parts += [name.encode(), b"\0", struct.pack("<d", float(q[name]))]
    elif q is not None:
        v = np.ascontiguousarray(q, dtype="<f8").reshape(-1)
        parts += [b"q\0", struct.pack("<I", v.size), v.tobytes()]
    for name in sorted(poses):
        parts += [b"pose\0", name.encode(), b"\0", np.ascontiguousarray(poses[name], dtype="<f8").tobytes()]
    return b"".join(parts)


def inputs_sha256(robot: str | None, q: Any, poses: Mapping[str, np.ndarray]) -> str:
    """Hex sha256 of ``inputs_bytes(robot, q, poses)``: a reply's ``inputs_sha256``."""
    return hashlib.sha256(inputs_bytes(robot, q, poses)).hexdigest()


def request_sha256(req: Any) -> str:
    """``inputs_sha256`` of a DistanceRequest (its robot, q and poses as decoded)."""
    return inputs_sha256(req.robot, req.q, req.pose_matrices())
