"""The side panel's text: what the view says about the server, the pairs, the controller and the clouds.

Plain functions of the feed's data returning Markdown; each paragraph (split by a
blank line) is one line of the panel. Distances are shown in metres with three
decimals (millimetres): the "display rounding" a reader compares with.
"""
from __future__ import annotations

import math
import re
from typing import Any, Iterable

from clearance.client.view.colors import CLEAR, pair_state
from clearance.proto import control

NOT_ANSWERING = "server not answering"
#: Controller states as the panel says them.
CONTROLLER_WORDS = {control.MOVING: "moving", control.ESCAPING: "moving (via-point: out of a local minimum)",
                    control.PROTECTIVE_STOP: "protective stop", control.STALLED: "stalled",
                    control.REACHED: "reached", control.IDLE: "idle"}


def esc(text: str) -> str:
    """Text with Markdown's special characters escaped (cloud names may hold '_')."""
    return re.sub(r"([\\`*_{}\[\]()#+!|<>~])", r"\\\1", str(text))


def metres(x: float) -> str:
    """'0.209 m' (3 decimals), 'clear' for inf, '-' for NaN."""
    if math.isnan(x):
        return "-"
    return f"{x:.3f} m"


def ms(x_s: float | None) -> str:
    return "-" if x_s is None or not math.isfinite(x_s) else f"{x_s * 1e3:.3f} ms"


def server_md(health: Any, stats: Any, scene: Any, now_s: float, last_error: str = "") -> str:
    """The server's line: answering, its scene, its latency (p50 / p99 of its stats window); or not answering."""
    if not health.answering:
        waited = now_s - health.since_s
        why = f" ({esc(health.error)})" if health.error else ""
        return f"**{NOT_ANSWERING}** for {waited:.1f} s, retrying{why}"
    lines = ["**server** answering"]
    if scene is not None:
        lines[0] += f": scene {esc(scene.objects.scene)}, version {scene.version}, range {scene.objects.range_m:g} m"
    if stats is not None:
        lines.append(f"server latency p50 {ms(stats.distance_p50_s)}, p99 {ms(stats.distance_p99_s)} "
                     f"(last {stats.window_n} distance requests)")
    if last_error:
        lines.append(f"the view's query was refused: {esc(last_error)}")
    return "\n\n".join(lines)


def pair_line(a: str, b: str, distance_m: float, margin_m: float, range_m: float) -> str:
    """'grabber – environment: 0.209 m, margin 0.100 m (clear)'."""
    state = pair_state(distance_m, margin_m)
    d = f"> {range_m:.3f} m" if math.isinf(distance_m) else metres(distance_m)
    return f"{esc(a)} – {esc(b)}: {d}, margin {margin_m:.3f} m ({state})"


def pairs_md(reply: Any, scene: Any, unposed: Iterable[Any]) -> str:
    """One line per monitored pair: the distance of the view's last answer, or why there is none."""
    if scene is None:
        return "pairs: (no scene yet)"
    lines = []
    if reply is not None:
        for p in reply.pairs:
            lines.append(pair_line(p.a, p.b, p.distance_m, p.margin_m, scene.objects.range_m))
    asked = {(p.a, p.b) for p in reply.pairs} if reply is not None else set()
    for p in scene.objects.pairs:
        if (p.a, p.b) in asked:
            continue
        why = "no pose known (no joint state heard of the robot that poses it)" if p in set(unposed) else "no answer"
        lines.append(f"{esc(p.a)} – {esc(p.b)}: {why}, margin {p.margin_m:.3f} m")
    return "\n\n".join(lines) if lines else "pairs: none monitored"


def controller_md(robot: str | None, status: Any, state_age_s: float | None,
                  goal_world: tuple[float, float, float] | None = None) -> str:
    """The controller's state (moving / protective stop / stalled / reached), its last goal heard,
    and the joint state's age."""
    lines = []
    if status is None:
        lines.append("controller: none heard")
    else:
        words = CONTROLLER_WORDS.get(status.state, status.state)
        line = f"controller: {words}"
        if status.state == control.PROTECTIVE_STOP and status.reason:
            line += f" ({esc(status.reason)})"
        if status.leg:
            line += f", leg {esc(status.leg)}"
        if math.isfinite(status.error_m):
            line += f", goal error {metres(status.error_m)}"
        lines.append(line)
    if goal_world is not None:
        lines.append("goal: " + ", ".join(f"{x:.3f}" for x in goal_world) + " m (world)")
    if robot is None:
        lines.append("robot: none in the scene")
    elif state_age_s is None:
        lines.append(f"joint state of {esc(robot)}: none heard")
    else:
        lines.append(f"joint state of {esc(robot)}: {state_age_s * 1e3:.0f} ms old")
    return "\n\n".join(lines)


def clouds_md(shown: Iterable[Any]) -> str:
    """One line per cloud: its point count, and 'decimated' when fewer are drawn."""
    lines = []
    for c in shown:
        line = f"cloud {esc(c.name)}: {c.n_points:,} points"
        if c.decimated:
            line += f", decimated: {len(c.points_local):,} shown"
        lines.append(line)
    return "\n\n".join(lines) if lines else "clouds: none"


def legend_md() -> str:
    from clearance.client.view.colors import WITHIN_2X, WITHIN_MARGIN

    return (f"lines: closest points of each pair; red {WITHIN_MARGIN}, orange {WITHIN_2X}, green {CLEAR}; "
            "blue the TCP trail, magenta the goal")


def footer_md(rate_hz: float, frames: int) -> str:
    return f"updates: {rate_hz:.1f} Hz, frame {frames}"
