"""Shared test helpers: seeded random rigid poses and clouds."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def random_pose(rng: np.random.Generator, translation_scale: float = 1.0) -> np.ndarray:
    """A random proper rigid transform T (4, 4) with translation ~ N(0, scale)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    T[:3, 3] = rng.normal(scale=translation_scale, size=3)
    return T


def with_echo(reply: dict, request_payload: bytes) -> bytes:
    """A stand-in server's msgpack reply map answering the request it came for: the fields that tie it to the
    request (request_id, state_stamp_s, inputs_sha256: proto.messages.echo_of) added, as a real server does."""
    from clearance.proto import codec
    from clearance.proto.messages import DistanceRequest, echo_of

    return codec.dumps({**reply, **echo_of(DistanceRequest.decode(request_payload))}, codec.MSGPACK)
