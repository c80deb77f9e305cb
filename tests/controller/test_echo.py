"""Answers tied to their question (controller.echo): the real service's replies against the questions asked.

The replies come from the server's own handlers (server.service.handlers.Service over the paper scene, the
compiled hot path and the Python path), decoded as the client decodes them; every kind of mismatch (no echo,
another id, a replay of an earlier cycle, another stamp, other joints or poses) must be refused.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from clearance.controller.echo import Question, check_echo
from clearance.controller.trust import UntrustedDistance
from clearance.proto import codec
from clearance.proto.messages import DistanceReply, DistanceRequest
from clearance.server.engine import DistanceEngine
from clearance.server.model.kinematics import DEFAULT_CRANE, link_poses
from clearance.server.scene import load_scene
from clearance.server.service.handlers import Service

M = DEFAULT_CRANE


@pytest.fixture(scope="module")
def service():
    sc = load_scene(None)
    return Service(DistanceEngine.of_scene(sc), scene_name="paper", scene=sc)


def _ask(svc, req, *, hot: bool):
    data = req.encode()
    out = svc.distance_hot(data, codec.MSGPACK, time.perf_counter()) if hot else None
    if out is None:
        rep = svc.handle("distance", "k", data, codec.MSGPACK)
        assert rep.ok, rep
        out = rep.payload
    return DistanceReply.decode(out)


def _q(rng):
    return rng.uniform(M.lower, M.upper)


@pytest.mark.parametrize("hot", [True, False])
def test_a_reply_to_the_question_passes_on_both_paths(service, hot):
    rng = np.random.default_rng(1)
    for seq in range(1, 40):
        q = _q(rng)
        stamp = 1000.0 + 0.01 * seq
        rep = _ask(service, DistanceRequest(robot="crane", q=q, request_id=seq, state_stamp_s=stamp), hot=hot)
        check_echo(rep, Question.of(seq, stamp, robot="crane", q=q))
        check_echo(rep, Question.of(seq, stamp, robot="crane", q=tuple(q.tolist())))  # as a JointState holds it
        # the arm's way: poses of the link clouds
        poses = {n: T for n, T in link_poses(M, q).items() if n in ("base", "column", "boom", "jib", "telescope")}
        poses["grabber"] = service.scene.poses_from_joints("crane", q)["grabber"]
        rep = _ask(service, DistanceRequest(poses, request_id=seq, state_stamp_s=stamp), hot=hot)
        check_echo(rep, Question.of(seq, stamp, poses=poses))


def test_every_mismatch_is_refused_with_its_reason(service):
    rng = np.random.default_rng(2)
    q, q_other = _q(rng), _q(rng)
    earlier = _ask(service, DistanceRequest(robot="crane", q=q_other, request_id=6, state_stamp_s=0.05), hot=True)
    rep = _ask(service, DistanceRequest(robot="crane", q=q, request_id=7, state_stamp_s=0.06), hot=True)
    ask = Question.of(7, 0.06, robot="crane", q=q)
    check_echo(rep, ask)
    old_style = _ask(service, DistanceRequest(robot="crane", q=q), hot=True)  # an older client's: no echo
    no_stamp = _ask(service, DistanceRequest(robot="crane", q=q, request_id=7), hot=True)
    cases = [
        (old_style, ask, "without the request's id"),
        (earlier, ask, "for request 6, not this cycle's 7"),  # replayed from the cycle before
        (rep, Question.of(8, 0.06, robot="crane", q=q), "for request 7, not this cycle's 8"),
        (rep, Question.of(7, 0.07, robot="crane", q=q), "joint state stamped 0.06"),
        (no_stamp, ask, "without the joint state's stamp"),
        (rep, Question.of(7, 0.06, robot="crane", q=q + [0.0, 0.0, 0.0, 1e-9]), "for other inputs"),
        (rep, Question.of(7, 0.06, robot="other", q=q), "for other inputs"),
        (rep, Question.of(7, 0.06, poses=link_poses(M, q)), "for other inputs"),
    ]
    for reply, question, why in cases:
        with pytest.raises(UntrustedDistance, match=why):
            check_echo(reply, question)


def test_random_replies_pass_only_for_their_own_question(service):
    """Property: over seeded random questions, each reply passes for its own question and for no other."""
    rng = np.random.default_rng(3)
    asked = []
    for seq in rng.integers(0, 2**63, size=25):
        q = _q(rng)
        stamp = float(rng.uniform(0.0, 1e6))
        req = DistanceRequest(robot="crane", q=q, request_id=int(seq), state_stamp_s=stamp)
        asked.append((Question.of(int(seq), stamp, robot="crane", q=q), _ask(service, req, hot=bool(seq % 2))))
    for i, (question, _) in enumerate(asked):
        for j, (_, reply) in enumerate(asked):
            if i == j:
                check_echo(reply, question)
            else:
                with pytest.raises(UntrustedDistance):
                    check_echo(reply, question)
