"""Which link pairs of two robots to monitor against each other: the self pairs' "never" / "always" steps over
both robots' configurations.

Every link with geometry of robot A against every link with geometry of robot B starts monitored, then:

1. **fixed**: both links are fixed to their bases: their distance never changes, nothing to watch.
2. **never**: ``samples`` uniform random configurations of each robot (within its limits, continuous joints over
   [-pi, pi]; A's k-th with B's k-th): a pair whose links' bounding spheres are never within ``reach_m`` of each
   other (the pair's range: farther it reads clear) is disabled. The spheres' gap is a lower bound of the links'
   distance, so a pair disabled here was never within reach in any sample; as for the self pairs, "never" is a
   sampling result (rule of three: within reach in less than 3 / samples of the configurations, 95 % confidence).
3. **always**: pairs whose spheres overlap in more than ``always_fraction`` of the samples are tested on the
   meshes (self_collision's checker: python-fcl, and one link inside the other's closed solid) in a batch of
   ALWAYS_BATCH of them; in contact in more than ``always_fraction`` of that batch: disabled (two robots bolted
   together: their touching bases).

The rest are the cross pairs to monitor. Reproducible for a seed (one generator, A's configurations first).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from clearance.server.model.self_collision import ALWAYS_BATCH, DEFAULT_ALWAYS_FRACTION

FIXED, NEVER, ALWAYS = "fixed", "never", "always"
#: Random configuration pairs of the "never" step unless the scene says otherwise.
DEFAULT_CROSS_SAMPLES = 2000


@dataclass(frozen=True)
class CrossPairs:
    """Link pairs of robots a and b: checked ((link_a, link_b), ...) and disabled {(link_a, link_b): reason}."""

    robot_a: str
    robot_b: str
    checked: tuple[tuple[str, str], ...]
    disabled: Mapping[tuple[str, str], str]
    samples: int


def link_spheres(robot: Any) -> dict[str, tuple[np.ndarray, float]]:
    """link -> (centre (3,) link frame, radius m) enclosing the link's cloud (a UrdfRobot's clouds)."""
    out = {}
    for link, lc in robot.clouds.items():
        p = np.asarray(lc.points_link, dtype=np.float64)
        c = (p.min(axis=0) + p.max(axis=0)) / 2.0
        out[link] = (c, float(np.linalg.norm(p - c, axis=1).max()))
    return out


def _sample_frames(tree: Any, rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = tree.sampling_bounds()
    return tree.frames_batch(rng.uniform(lo, hi, size=(n, tree.dof)))


def cross_pairs(a: Any, b: Any, *, reach_m: float, samples: int = DEFAULT_CROSS_SAMPLES, seed: int = 0,
                always_fraction: float = DEFAULT_ALWAYS_FRACTION) -> CrossPairs:
    """The cross pairs of UrdfRobots ``a`` and ``b`` (module docstring); reach_m : the pairs' range, metres."""
    rng = np.random.default_rng(seed)
    Fa, Fb = _sample_frames(a.tree, rng, samples), _sample_frames(b.tree, rng, samples)
    sa, sb = link_spheres(a), link_spheres(b)
    checked: list[tuple[str, str]] = []
    disabled: dict[tuple[str, str], str] = {}
    overlapping = []
    for la, (ca, ra) in sa.items():
        ia = a.tree.link_index(la)
        wa = np.einsum("bij,j->bi", Fa[:, ia, :3, :3], ca) + Fa[:, ia, :3, 3]
        for lb, (cb, rb) in sb.items():
            if a.tree.is_fixed_to_base(la) and b.tree.is_fixed_to_base(lb):
                disabled[(la, lb)] = FIXED
                continue
            ib = b.tree.link_index(lb)
            wb = np.einsum("bij,j->bi", Fb[:, ib, :3, :3], cb) + Fb[:, ib, :3, 3]
            gap = np.linalg.norm(wa - wb, axis=1) - ra - rb
            if not (gap <= reach_m).any():
                disabled[(la, lb)] = NEVER
            elif (gap < 0.0).mean() > always_fraction:
                overlapping.append((la, lb))
            else:
                checked.append((la, lb))
    for la, lb in overlapping:
        if _always_in_contact(a, b, la, lb, Fa[:ALWAYS_BATCH], Fb[:ALWAYS_BATCH], always_fraction):
            disabled[(la, lb)] = ALWAYS
        else:
            checked.append((la, lb))
    return CrossPairs(a.name, b.name, tuple(checked), disabled, samples)


def _always_in_contact(a: Any, b: Any, la: str, lb: str, Fa: np.ndarray, Fb: np.ndarray, fraction: float) -> bool:
    """In contact (the meshes, python-fcl) in more than ``fraction`` of the configurations Fa, Fb (B, n, 4, 4)."""
    from clearance.server.model.link_geometry import link_meshes
    from clearance.server.model.self_collision import _Checker

    ka, kb = f"a:{la}", f"b:{lb}"
    meshes = {ka: link_meshes(a.robot)[la], kb: link_meshes(b.robot)[lb]}
    checker = _Checker([ka, kb], meshes, 0.0)
    ia, ib = a.tree.link_index(la), b.tree.link_index(lb)
    hits = sum(checker.contact(ka, kb, Fa[k, ia], Fb[k, ib]) for k in range(len(Fa)))
    return hits > int(len(Fa) * fraction)
