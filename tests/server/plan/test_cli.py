"""`clearance plan` as a user runs it: a real subprocess on the paper scene, its printout and its saved plan."""
from __future__ import annotations

import subprocess
import sys

import pytest

from clearance.proto import codec
from clearance.proto.messages import PlanReply
from clearance.server.bench.validity import PLAN_PROBLEMS

pytest.importorskip("ompl")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "clearance.client.cli", "plan", *args], capture_output=True,
                          text=True, timeout=120)


def test_plan_prints_and_saves_the_path(tmp_path):
    start, goal = PLAN_PROBLEMS["paper"]
    out = tmp_path / "plan.json"
    r = _run("--scene", "paper", f"--start={','.join(map(str, start))}", f"--goal={','.join(map(str, goal))}",
             "--seed", "3", "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("solved: rrt_connect") and "every segment certified: True" in r.stdout
    rep = PlanReply.decode(out.read_bytes(), codec.JSON)
    assert rep.solved and rep.certified and list(rep.waypoints_q[0]) == start and list(rep.waypoints_q[-1]) == goal
    assert f"wrote {out}" in r.stdout


def test_bad_input_is_one_line_and_exit_code_1():
    r = _run("--scene", "paper", "--goal", "9,0,0,0", "--out", "-")
    assert r.returncode == 1
    assert r.stderr.strip() == ("clearance plan: q_goal: joint 'slew' = 9.0 is outside its limits "
                                "[-2.9670597283903604, 2.9670597283903604]")
