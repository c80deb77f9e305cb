"""Shared test helpers: seeded random rigid poses and clouds."""
from __future__ import annotations

import functools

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


def paper_objects_reply(scene_name: str) -> bytes:
    """An ``objects`` reply of the paper scene (its clouds' extents, as `clearance serve` reports them), for a
    test that stands in for the server: the controller checks every answer's closest points against them."""
    from clearance.proto.messages import CloudInfo, ObjectsReply
    from clearance.server.scene import load_scene

    infos = []
    for name, c in load_scene(None).clouds.items():
        p = c.points_local
        centre = (p.min(axis=0) + p.max(axis=0)) / 2.0
        radius = float(np.sqrt(((p - centre) ** 2).sum(axis=1).max()))
        infos.append(CloudInfo(name, c.frame, len(p), 1, "00" * 32, tuple(centre.tolist()), radius))
    return ObjectsReply(scene_name, 1, 1.0, "fast", tuple(infos)).encode()


@functools.lru_cache(maxsize=None)
def _paper_centres_local() -> dict:
    from clearance.server.scene import load_scene

    return {n: (c.points_local.min(axis=0) + c.points_local.max(axis=0)) / 2.0 for n, c in load_scene(None).clouds.items()}


def paper_link_centre_world(poses: dict, link: str) -> np.ndarray:
    """(3,) world point at the centre of a paper-scene link's cloud posed by ``poses`` (link -> T_world_link):
    a closest point a stand-in server can answer that lies on the link's extent (the scene read once)."""
    T = poses[link]
    return T[:3, :3] @ _paper_centres_local()[link] + T[:3, 3]
