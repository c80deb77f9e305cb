"""The controller's benchmarks run against the code as it is (`clearance law-bench`, `clearance cycle-bench`): a
bench whose stand-ins drift from the loop stops at its first cycle and reports nothing."""
from __future__ import annotations

from clearance.controller import cycle_bench, law_bench


def test_the_law_bench_steps_both_robots_with_their_near_pairs_and_no_stop():
    for robot, near in (("crane", 3), ("iiwa", 6)):
        r = law_bench.run_case(robot, "avoid", near, 40)
        assert r["steps"] == 40 and r["stops"] == 0 and abs(r["near"] - near) < 1e-9, (robot, r)
        assert 0.0 < r["p50_us"] <= r["p99_us"] <= r["max_us"], r


def test_the_cycle_bench_runs_the_loop_with_fresh_trusted_answers():
    """The loop in this process (its pacing, checks, law, publishing), its transport replaced: the answers are
    tied to their questions and trusted, so the crane moves (a few stops on a loaded machine: a late state)."""
    r = cycle_bench.run_case(150, 0.0)
    assert r["cycles"] > 50 and r["fresh"] >= 0.5 * r["cycles"] and r["moving"] >= 0.5 * r["cycles"], r
    assert 0.0 < r["compute_p50_us"] <= r["compute_p99_us"], r
