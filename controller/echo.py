"""Is a distance answer the answer to this cycle's question: the echo of its request id, joint-state stamp and inputs.

A request carries an id (the controller's cycle sequence number) and the stamp
of the joint state it was made from; the server's reply echoes both and carries
``inputs_sha256``, the sha256 of the inputs it used (proto.digest: the robot
and q, or the posed clouds' names and 4x4 poses). ``check_echo`` refuses, as
UntrustedDistance (a protective stop), a reply that

- echoes no id (a server that does not tie replies: it may answer anything),
- echoes another id (a replayed or crossed reply: an earlier cycle's, the robot
  elsewhere by now),
- echoes another stamp (a reply for another joint state), or
- reports other inputs than the ones asked about.

The Client already raises ReplyMismatch for each of these; the loop checks
again itself, on the question it built, so no layer below it is trusted with it.

The loop's core calls, per cycle (one line each)::

    question = Question.of(seq, st.stamp_s, robot=robot, q=st.q)   # or poses=... for an arm
    reply = client.distance(robot=robot, q=st.q, request_id=seq, state_stamp_s=st.stamp_s)
    check_echo(reply, question)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from clearance.controller.trust import UntrustedDistance
from clearance.proto.digest import inputs_sha256


@dataclass(frozen=True)
class Question:
    """What a distance request asked: its id, the joint state's stamp (s, or None) and the inputs' sha256."""

    request_id: int
    state_stamp_s: float | None
    inputs_sha256: str

    @classmethod
    def of(cls, request_id: int, state_stamp_s: float | None, *, robot: str | None = None, q: Any = None,
           poses: Mapping[str, Any] | None = None) -> "Question":
        """The question of a request with these inputs: robot and q ((dof,) rad / m, or a map joint name -> value)
        and / or poses (name -> T_world_<name>, (4, 4)), as Client.distance sends them."""
        return cls(int(request_id), None if state_stamp_s is None else float(state_stamp_s),
                   inputs_sha256(robot, q, poses or {}))


def check_echo(reply: Any, question: Question) -> None:
    """UntrustedDistance unless ``reply`` (a DistanceReply, duck-typed) echoes ``question`` (module docstring)."""
    got_id = getattr(reply, "request_id", None)
    if not isinstance(got_id, int) or isinstance(got_id, bool):
        raise UntrustedDistance(f"distance answer without the request's id (expected {question.request_id}): "
                                "it cannot be tied to this cycle's question")
    if got_id != question.request_id:
        raise UntrustedDistance(f"distance answer for request {got_id}, not this cycle's {question.request_id} "
                                "(a replayed or crossed reply)")
    if question.state_stamp_s is not None:
        got = getattr(reply, "state_stamp_s", None)
        if not isinstance(got, float):
            raise UntrustedDistance(f"distance answer without the joint state's stamp (expected "
                                    f"{question.state_stamp_s!r})")
        if not (math.isfinite(got) and got == question.state_stamp_s):
            raise UntrustedDistance(f"distance answer for the joint state stamped {got!r}, not "
                                    f"{question.state_stamp_s!r}")
    got_sha = getattr(reply, "inputs_sha256", None)
    if got_sha != question.inputs_sha256:
        raise UntrustedDistance(f"distance answer for other inputs (sha256 {str(got_sha)[:16]}..., asked "
                                f"{question.inputs_sha256[:16]}...): not the joints / poses of this request")
