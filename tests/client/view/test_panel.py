"""The side panel's text (client/view/panel.py): what a reader compares with the server's answers."""
from __future__ import annotations

import math
import time

import numpy as np

from clearance.client.view import panel
from clearance.client.view.clouds import ShownCloud
from clearance.client.view.feed import Health, SceneState
from clearance.proto import control
from clearance.proto.messages import CloudInfo, DistanceReply, ObjectsReply, Pair, PairResult, StatsReply


def _scene() -> SceneState:
    clouds = tuple(CloudInfo(n, f, 10, 1, "0" * 64) for n, f in (("arm_1", "arm_1"), ("env", "world"), ("pallet", "pallet")))
    pairs = (Pair("arm_1", "env", 0.1), Pair("pallet", "env", 0.2))
    return SceneState(ObjectsReply("s", 4, 1.0, "fast", clouds, pairs), {})


def _result(a: str, b: str, d: float, margin: float) -> PairResult:
    p = np.full(3, np.nan) if math.isinf(d) else np.zeros(3)
    return PairResult(a, b, d, d if math.isfinite(d) else 1.0, p, p, np.zeros(3), margin, d <= margin)


def test_pair_lines_round_to_the_millimetre_and_say_the_state():
    assert panel.pair_line("a", "b", 0.15049, 0.1, 1.0) == "a – b: 0.150 m, margin 0.100 m (within 2x margin)"
    assert panel.pair_line("a", "b", 0.0996, 0.1, 1.0) == "a – b: 0.100 m, margin 0.100 m (within margin)"
    assert panel.pair_line("a", "b", 0.5, 0.1, 1.0) == "a – b: 0.500 m, margin 0.100 m (clear)"
    assert panel.pair_line("a", "b", math.inf, 0.1, 1.5) == "a – b: > 1.500 m, margin 0.100 m (clear)"


def test_names_are_escaped_for_markdown():
    assert panel.esc("arm_1") == r"arm\_1"
    assert panel.esc("a*b[c]") == r"a\*b\[c\]"


def test_pairs_not_asked_say_why():
    sc = _scene()
    reply = DistanceReply((_result("arm_1", "env", 0.25, 0.1),), 4)
    text = panel.pairs_md(reply, sc, [sc.objects.pairs[1]])
    lines = text.split("\n\n")
    assert lines[0] == r"arm\_1 – env: 0.250 m, margin 0.100 m (clear)"
    assert lines[1].startswith("pallet – env: no pose known")
    assert panel.pairs_md(None, None, []) == "pairs: (no scene yet)"


def test_the_server_line_says_when_it_is_not_answering():
    now = time.monotonic()
    h = Health(False, now - 3.25, "NoServer: no server answered", True)
    assert panel.server_md(h, None, None, now).startswith(f"**{panel.NOT_ANSWERING}** for 3.2 s, retrying (NoServer")
    ok = Health(True, now, "", True)
    st = StatsReply(10.0, 4, {}, {}, 2000, 8.3e-5, 1.8e-4, 3e-4)
    text = panel.server_md(ok, st, _scene(), now)
    assert "scene s, version 4" in text and "p50 0.083 ms, p99 0.180 ms (last 2000 distance requests)" in text
    assert panel.NOT_ANSWERING not in text


def test_controller_states_are_said_in_words():
    st = control.Status(0.0, control.PROTECTIVE_STOP, "leg-1", error_m=math.nan, reason="distance answer late")
    text = panel.controller_md("crane", st, 0.004, (1.0, 2.0, 3.0))
    assert text.split("\n\n") == ["controller: protective stop (distance answer late), leg leg-1",
                                  "goal: 1.000, 2.000, 3.000 m (world)", "joint state of crane: 4 ms old"]
    for state, words in ((control.MOVING, "moving"), (control.STALLED, "stalled"), (control.REACHED, "reached")):
        assert panel.controller_md("crane", control.Status(0.0, state, error_m=0.01), None).startswith(
            f"controller: {words}, goal error 0.010 m")
    assert panel.controller_md(None, None, None) == "controller: none heard\n\nrobot: none in the scene"


def test_decimated_clouds_are_said_so():
    whole = ShownCloud("env", "world", 3, np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint8))
    cut = ShownCloud("survey", "world", 1_000_000, np.zeros((100_000, 3), np.float32), np.zeros((100_000, 3), np.uint8))
    assert panel.clouds_md([whole, cut]).split("\n\n") == [
        "cloud env: 3 points", "cloud survey: 1,000,000 points, decimated: 100,000 shown"]
