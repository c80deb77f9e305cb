"""The demo report's attribution of deadline misses to machine stalls (controller/experiment/report.py)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from clearance.controller.experiment import report
from clearance.proto.control import TELEMETRY_FIELDS


def _data(ticks: np.ndarray, lateness: np.ndarray) -> dict:
    tel = np.zeros((len(ticks), len(TELEMETRY_FIELDS)))
    f = list(TELEMETRY_FIELDS)
    tel[:, f.index("stamp_s")] = ticks
    tel[:, f.index("tick_s")] = ticks
    tel[:, f.index("lateness_s")] = lateness
    return {"tel": tel, "tel_fields": np.array(TELEMETRY_FIELDS, dtype=str)}


def test_misses_are_matched_with_the_probe_stalls_they_overlap():
    ticks = 100.0 + 0.01 * np.arange(1000)
    late = np.full(1000, -0.008)
    late[[100, 500, 900]] = 0.004  # three late cycles
    runs = [SimpleNamespace(t_start=100.0, t_end=108.0)]  # the one at 900 (109.0 s) is outside the legs
    stalls = [(ticks[100] + 0.003, 0.020),  # overlaps cycle 100
              (ticks[700], 0.030)]  # a stall with no late cycle
    out = report.misses_during_stalls(_data(ticks, late), runs, stalls)
    assert out == {"deadline_miss_cycles": 2, "deadline_miss_cycles_during_probe_stalls": 1}


def test_without_a_probe_the_attribution_is_unknown_not_zero():
    ticks = 100.0 + 0.01 * np.arange(10)
    late = np.full(10, -0.008)
    late[3] = 0.001
    out = report.misses_during_stalls(_data(ticks, late), [SimpleNamespace(t_start=99.0, t_end=200.0)], None)
    assert out == {"deadline_miss_cycles": 1, "deadline_miss_cycles_during_probe_stalls": None}


def test_protective_stops_are_reported_with_their_reasons_and_outside_the_legs():
    ticks = 100.0 + 0.01 * np.arange(100)
    data = _data(ticks, np.full(100, -0.008))
    f = list(TELEMETRY_FIELDS)
    code = np.ones(100)
    code[[10, 11, 40, 90]] = 5  # two stops in the leg (10-11 is one), one after it
    data["tel"][:, f.index("state_code")] = code
    data["status_log"] = [(ticks[10], "protective_stop", "cli", "no fresh distance answer (RequestTimeout: ...)"),
                          (ticks[12], "moving", "cli", ""),
                          (ticks[40], "protective_stop", "cli", "joint state too old (41.0 ms > 30.0 ms)"),
                          (ticks[41], "moving", "cli", ""),
                          (ticks[90], "protective_stop", "cli", "after the leg")]
    runs = [SimpleNamespace(t_start=100.0, t_end=100.5)]
    assert report.stop_reasons(data, 100.0, 100.5) == ["no fresh distance answer (RequestTimeout: ...)",
                                                       "joint state too old (41.0 ms > 30.0 ms)"]
    assert report.stops_outside_legs(data, runs) == 1
