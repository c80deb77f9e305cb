"""A demo's verdict in words: the legs table, the acceptance list and the timing by cause, printed at the end of
the run and written as the report folder's page (report.md, beside metrics.json and the pictures it links)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

from clearance.controller.experiment.base.late_cycles import CAUSES

#: What each cause means, in the report's words (controller.experiment.base.late_cycles).
CAUSE_WORDS = {"machine": "machine stall (the controller-priority probe held off too)",
               "late wake-up": "late wake-up (the cycle's work fitted the period; the probes were not held off)",
               "server starved": "late answer while the server-priority probe was held off",
               "late answer": "late answer alone", "own work": "the controller's own work"}
LEG_COLUMNS = ("controller", "leg", "reached", "goal err m", "time s", "min clear m", "contacts", "penetr. m",
               "path m", "ratio", "misses", "stops", "late used", "rtt p50/p99/max ms")


def json_default(x: Any) -> Any:
    """json.dumps's default for numpy values."""
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_metrics(out: Path, metrics: dict) -> Path:
    p = out / "metrics.json"
    p.write_text(json.dumps(metrics, indent=2, default=json_default))
    return p


def _n(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


def _f(x: Any, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def leg_rows(metrics: dict) -> list[tuple[str, ...]]:
    """One row of LEG_COLUMNS per leg."""
    rows = []
    for m in metrics["legs"]:
        rtt = m["server_rtt_ms"]
        rows.append((
            m["controller"], m["leg"], "yes" if m["reached"] else "NO", f"{m['goal_error_m']:.4f}",
            _f(m["duration_s"], ".1f"), _f(m["min_clearance_environment_m"], ".3f"),
            str(m["contacts"]["count"]), f"{m['contacts']['max_penetration_m']:.3f}", f"{m['tcp_path_m']:.3f}",
            f"{m['path_ratio']:.3f}" if m["path_ratio"] else "-", str(m["deadline_misses"]),
            str(m["protective_stops"]), str(m["late_answers_used"]),
            "/".join(_f(rtt[k], ".2f") for k in ("p50", "p99", "max")),
        ))
    return rows


def _value(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def timing_lines(metrics: dict) -> list[str]:
    """The scheduler probes, the legs' deadline misses by cause, the check against the controller's own count."""
    run, tot = metrics.get("run", {}), metrics.get("totals", {})
    lines = []
    for key, where in (("scheduler_probe", "at the controller's priority"),
                       ("scheduler_probe_server_priority", "at the server's priority")):
        p = run.get(key)
        if p:
            lines.append(f"scheduler probe {where} (a bare 100 Hz sleep loop): {p['late_over_10ms']} wake-ups > 10 ms "
                         f"late of {p['ticks']}, max {p['max_ms']:.1f} ms")
        elif key in run:
            lines.append(f"scheduler probe {where}: no report (the timing verdict cannot tell machine stalls apart)")
    lc = tot.get("late_cycles_by_cause")
    if lc is not None:
        causes = ", ".join(f"{lc['classes'][c]} {CAUSE_WORDS[c]}" for c in CAUSES if lc["classes"][c])
        lines.append(f"deadline misses in the legs: {lc['deadline_misses']} ({_n(lc['late_cycles'], 'late cycle')} + "
                     f"{_n(lc['skipped_ticks'], 'tick')} skipped)" + (f"; by cause: {causes}" if causes else ""))
    chk = tot.get("deadline_misses_controller_check")
    if chk and chk.get("agree") is False:
        lines.append(f"the controller's own count of deadline misses differs from the recording's: {chk['processes']}")
    return lines


def summary_table(metrics: dict, notes: Sequence[str] = ()) -> str:
    """A plain-text table of the legs, the acceptance verdicts, the timing by cause, the stops, the verdict."""
    rows = [LEG_COLUMNS, *leg_rows(metrics)]
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    lines.append("")
    for c in metrics["acceptance"]["criteria"]:
        lines.append(f"  [{'PASS' if c['pass'] else 'FAIL'}] {c['criterion']}: {_value(c['value'])}")
    lines += [f"  {x}" for x in (*timing_lines(metrics), *notes, *stop_lines(metrics))]
    lines.append(f"acceptance: {'PASS' if metrics['acceptance']['pass'] else 'FAIL'}")
    return "\n".join(lines)


def stop_lines(metrics: dict) -> list[str]:
    return [f"protective stop in {m['controller']} {m['leg']}: {why}"
            for m in metrics["legs"] for why in m.get("protective_stop_reasons", ())]


def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|")


def report_page(metrics: dict, title: str, pictures: Sequence[tuple[str, str]], notes: Sequence[str] = (),
                links: Sequence[tuple[str, str]] = ()) -> str:
    """report.md: the run, the legs table, the acceptance list, the timing by cause, the pictures.

    pictures : (file name in the report folder, caption); links : (file name, what it is), e.g. the comparison's.
    """
    acc = metrics["acceptance"]
    lines = [f"# {title}: acceptance {'PASS' if acc['pass'] else 'FAIL'}", "", *_run_lines(metrics), "",
             "## Legs", "", "| " + " | ".join(LEG_COLUMNS) + " |", "|" + "---|" * len(LEG_COLUMNS)]
    lines += ["| " + " | ".join(_md_escape(c) for c in r) + " |" for r in leg_rows(metrics)]
    lines += ["", "## Acceptance", ""]
    for c in acc["criteria"]:
        limit = "" if c["limit"] is None else f" (limit {_value(c['limit'])})"
        verdict = "PASS" if c["pass"] else "FAIL"
        lines.append(f"- **{verdict}** {_md_escape(c['criterion'])}: {_value(c['value'])}{limit}")
    lines += ["", "## Timing and stops", ""]
    lines += [f"- {_md_escape(x)}" for x in (*timing_lines(metrics), *notes, *stop_lines(metrics))] or ["- none"]
    lines += ["", "## Pictures", ""]
    for name, caption in pictures:
        lines += [f"![{caption}]({name})", "", f"*{caption}*", ""]
    if links:
        lines += ["## Files", ""] + [f"- [{name}]({name}): {what}" for name, what in links] + [""]
    return "\n".join(lines)


def _run_lines(metrics: dict) -> list[str]:
    run = metrics.get("run", {})
    la0, la1 = run.get("load_average_at_start_1_5_15"), run.get("load_average_1_5_15")
    load = ", ".join(f"{what} {' / '.join(f'{x:.2f}' for x in la)}"
                     for what, la in (("start", la0), ("end", la1)) if la)
    out = []
    if run.get("command"):
        out.append(f"Command: `{run['command']}`.")
    out.append(f"Machine: {run.get('cpus')} CPUs, load average (1 / 5 / 15 min) {load or 'not known'}; "
               f"SCHED_FIFO {'on' if run.get('realtime_sched_fifo') else 'off'}; law `{run.get('law')}`; "
               f"{'quick run' if run.get('quick') else 'full run'}, {run.get('wall_s', 0.0):.0f} s.")
    return out


def write_report_page(out: Path, metrics: dict, title: str, pictures: Sequence[tuple[str, str]],
                      notes: Sequence[str] = (), links: Sequence[tuple[str, str]] = ()) -> Path:
    """report.md in the report folder, linking only the pictures and files that are there."""
    pics = [(n, c) for n, c in pictures if (out / n).exists()]
    files = [(n, w) for n, w in links if (out / n).exists()]
    p = out / "report.md"
    p.write_text(report_page(metrics, title, pics, notes, files))
    return p
