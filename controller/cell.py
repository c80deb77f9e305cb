"""One arm of a cell with several: the controller's view of a robot whose link clouds carry a prefix.

A scene with two or more URDF robots names each robot's link clouds ``<cloud_prefix><link>`` (server.scene:
``left_iiwa_link_4``); the controller's law names them after its links (``iiwa_link_4``). A ``CellArm`` is the
robot's ArmSetup (controller.arm_scene.load_arm on its table without the cell's fields) and the server's monitored
pairs of the robot (its self, environment and cross pairs), with the names mapped both ways: ``law_name`` strips
the robot's own prefix and leaves every other cloud's (another robot's link, ``right_iiwa_link_5``, is an obstacle
to the law, as a world cloud is). ``views`` / ``reply`` rename a reply's pairs for the law; ``expected``: the monitored
pairs -> margins in the law's names (controller.cycle's CycleConfig.expected_pairs).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from msgspec.structs import replace as struct_replace

from clearance.controller.arm_scene import ArmSetup, load_arm

#: The fields of a cell's robot table that the controller's arm loader does not read (the server's alone).
CELL_FIELDS = ("cloud_prefix", "cross_margin_m", "cross_range_m", "cross_samples")


@dataclass(frozen=True)
class CellArm:
    """robot : its name in the scene. prefix : its clouds' cloud_prefix. setup : the ArmSetup of its table (the
    law's names). pairs : the server's monitored pairs naming a cloud of this robot, ((a, b, margin_m), ...) in
    the server's names and order."""

    robot: str
    prefix: str
    setup: ArmSetup
    pairs: tuple[tuple[str, str, float], ...]

    def law_name(self, cloud: str) -> str:
        """The law's name of a cloud: the robot's own link without the prefix, any other cloud as it is."""
        return cloud[len(self.prefix):] if self.prefix and cloud.startswith(self.prefix) else cloud

    def cloud_name(self, link: str) -> str:
        """The server's name of one of the robot's links."""
        return self.prefix + link

    @property
    def expected(self) -> dict[tuple[str, str], float]:
        """The monitored pairs -> their margins (m), in the law's names."""
        return {(self.law_name(a), self.law_name(b)): m for a, b, m in self.pairs}

    @property
    def server_pairs(self) -> tuple[tuple[str, str], ...]:
        """The monitored pairs (a, b) in the server's names (a request's ``pairs``)."""
        return tuple((a, b) for a, b, _ in self.pairs)

    def views(self, pairs: Iterable[Any]) -> list[Any]:
        """A reply's (or the engine's) pair results with the law's names (msgspec structs: replaced, not copied)."""
        return [struct_replace(p, a=self.law_name(p.a), b=self.law_name(p.b)) for p in pairs]

    def reply(self, reply: Any) -> Any:
        """A DistanceReply with its pairs in the law's names (its echo and every other field as they came)."""
        return struct_replace(reply, pairs=tuple(self.views(reply.pairs)))


def cell_arm(table: Mapping[str, Any], robot: str, scene_path: str,
             server_pairs: Iterable[Any]) -> CellArm:
    """The CellArm of ``robot`` of a cell's scene table. server_pairs : the server's monitored pairs (a, b,
    margin_m: server.scene.Scene.pairs, or an ``objects`` reply's); the robot's are those naming a cloud with its
    prefix. ValueError when the robot's table has no cloud_prefix (its clouds could not be told from the
    others')."""
    rt = dict(table["robots"][robot])
    prefix = str(rt.get("cloud_prefix", ""))
    if not prefix:
        raise ValueError(f"robots.{robot}.cloud_prefix: expected the prefix of its clouds in a cell, got none")
    for f in CELL_FIELDS:
        rt.pop(f, None)
    own = {**table, "robots": {**table["robots"], robot: rt}}
    setup = load_arm(own, robot, scene_path)
    pairs = tuple((p.a, p.b, float(p.margin_m)) for p in server_pairs
                  if p.a.startswith(prefix) or p.b.startswith(prefix))
    return CellArm(robot, prefix, setup, pairs)
