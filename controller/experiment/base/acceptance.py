"""A demo's acceptance: its criteria in order, each a value against a limit, and the verdict.

The criteria the crane's and the arm's demos share: an avoidance leg reaches
its goal, without contact, keeping CLEARANCE_FACTOR x the safety distance over
every pair; the return path at most RETURN_PATH_FACTOR x the forward one; the
conventional controller hits the obstacle; and the timing: no deadline miss
outside a machine stall (controller.experiment.base.late_cycles: a miss the
scheduler probes show the machine's is reported, not failed; without both
probes no miss can be told the machine's and the criterion fails).
"""
from __future__ import annotations

from typing import Any

from clearance.controller.experiment.base.late_cycles import unexplained

#: Acceptance thresholds: clearance >= 0.9 x the safety distance, return path <= 1.15 x the forward path.
CLEARANCE_FACTOR = 0.9
RETURN_PATH_FACTOR = 1.15
TIMING_CRITERION = "deadline misses outside machine stalls (the scheduler probes), all legs"


class Acceptance:
    """The criteria as they are checked: each {"criterion", "value", "limit", "pass"}."""

    def __init__(self) -> None:
        self.criteria: list[dict] = []

    def check(self, name: str, value: Any, limit: Any, ok: bool) -> None:
        self.criteria.append({"criterion": name, "value": value, "limit": limit, "pass": bool(ok)})

    def clean_leg(self, label: str, m: dict | None, goal_tol_m: float) -> None:
        """An avoidance leg (its leg_metrics, None: it did not run): reached, no contact, the clearance kept."""
        if m is None:
            self.check(f"{label}: leg ran", None, None, False)
            return
        self.check(f"{label}: reaches the goal within {goal_tol_m} m", m["goal_error_m"], goal_tol_m, m["reached"])
        n = m["contacts"]["count"]
        self.check(f"{label}: no contact (environment and self)", n, 0, n == 0)
        worst = min((v for v in m["min_clearance_over_margin"].values() if v is not None), default=None)
        self.check(f"{label}: min clearance >= {CLEARANCE_FACTOR} x the safety distance (every pair)", worst,
                   CLEARANCE_FACTOR, worst is not None and worst >= CLEARANCE_FACTOR)

    def return_path(self, forward: dict | None, back: dict | None) -> None:
        """The return leg's TCP path against the forward one's (both avoidance legs; nothing when one is missing)."""
        if not (forward and back):
            return
        ratio = back["tcp_path_m"] / forward["tcp_path_m"] if forward["tcp_path_m"] > 0 else None
        self.check(f"avoid: return path <= {RETURN_PATH_FACTOR} x forward path", ratio, RETURN_PATH_FACTOR,
                   ratio is not None and ratio <= RETURN_PATH_FACTOR)

    def hit(self, name: str, episodes: list[dict]) -> None:
        """A conventional leg that must hit its obstacle: at least one contact episode."""
        self.check(name, len(episodes), ">= 1", len(episodes) >= 1)

    def timing(self, by_cause: dict) -> None:
        """No deadline miss of the legs outside a machine stall (by_cause: late_cycles.classify)."""
        n = unexplained(by_cause)
        self.check(TIMING_CRITERION, n, 0, n == 0)

    def verdict(self) -> dict:
        """{"criteria": [...], "pass": every criterion passed}."""
        return {"criteria": self.criteria, "pass": all(c["pass"] for c in self.criteria)}
