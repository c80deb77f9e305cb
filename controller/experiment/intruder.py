"""A moving obstacle as a live scan would show it: a box whose cloud is put to the server at 10 Hz while it moves.

The obstacle (``Intrusion``) waits at ``p_out``, then from ``delay_s`` after its
start slides at ``speed_m_s`` to ``p_in`` (into the arm's way), stays there
``dwell_s``, and slides back out. Every ``1 / rate_hz`` the process puts its
cloud (the box's surface on a grid, world frame) to the server, replacing the
previous one, as a scanner that re-scans the working area would; the first put
adds the pairs (every given link against it). The true position is a function
of time (``Intrusion.centre_at``), so the report computes the ground truth
against the true box afterwards; each put is logged (monotonic stamp, centre,
round trip) to ``--log``. On exit (SIGTERM, or ``--exit-after-s``) the cloud is
deleted.

Run by `clearance demo --scene <arm scene>` as its own process:
``python -m clearance.controller.experiment.intruder --connect tcp/... --scene-name iiwa_table --pairs a,b,c``.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Intrusion:
    """The moving box: size (3,) m; p_out -> p_in (3,) its centre, world frame; the timing, seconds."""

    size_m: tuple[float, float, float] = (0.12, 0.12, 0.30)
    p_out: tuple[float, float, float] = (1.05, -0.22, 0.15)
    p_in: tuple[float, float, float] = (0.58, -0.24, 0.15)
    speed_m_s: float = 0.15
    delay_s: float = 1.0
    dwell_s: float = 3.0
    spacing_m: float = 0.015

    @property
    def travel_s(self) -> float:
        return float(np.linalg.norm(np.subtract(self.p_in, self.p_out))) / self.speed_m_s

    @property
    def duration_s(self) -> float:
        """From the start until it is back out."""
        return self.delay_s + 2 * self.travel_s + self.dwell_s

    def centre_at(self, t_s: float) -> np.ndarray:
        """(3,) the box's centre t_s seconds after the start."""
        a, b = np.asarray(self.p_out, dtype=float), np.asarray(self.p_in, dtype=float)
        T, t = self.travel_s, t_s - self.delay_s
        if t <= 0.0:
            return a
        if t < T:
            return a + (b - a) * (t / T)
        if t < T + self.dwell_s:
            return b
        if t < 2 * T + self.dwell_s:
            return b + (a - b) * ((t - T - self.dwell_s) / T)
        return a

    def solid(self, t_s: float) -> Any:
        from clearance.server.model.solids import BOX, Solid

        return Solid(BOX, tuple(self.centre_at(t_s).tolist()), size_m=tuple(self.size_m), name="intruder")

    @classmethod
    def from_table(cls, t: dict) -> "Intrusion":
        """From a scene's ``[demo.moving]`` table (fields as the dataclass's, lists for vectors)."""
        from clearance.server.model import tables

        w = "demo.moving"
        d = cls()
        tables.check_keys(t, {"size_m", "p_out", "p_in", "speed_m_s", "delay_s", "dwell_s", "spacing_m"}, w)
        return cls(tables.vector(t, "size_m", w, 3, d.size_m, sign="> 0"), tables.vector(t, "p_out", w, 3, d.p_out),  # type: ignore[arg-type]
                   tables.vector(t, "p_in", w, 3, d.p_in), tables.number(t, "speed_m_s", w, d.speed_m_s, sign="> 0"),  # type: ignore[arg-type]
                   tables.number(t, "delay_s", w, d.delay_s, sign=">= 0"), tables.number(t, "dwell_s", w, d.dwell_s, sign=">= 0"),
                   tables.number(t, "spacing_m", w, d.spacing_m, sign="> 0"))


def run(args: argparse.Namespace) -> int:
    from clearance.client.client import Client
    from clearance.proto.config import TransportConfig
    from clearance.server.model.solids import solids_cloud

    spec = Intrusion(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in json.loads(args.spec).items()})
    links = [x for x in args.pairs.split(",") if x]
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    period = 1.0 / args.rate_hz
    log: list[dict] = []
    with Client.open(TransportConfig(listen=(), connect=tuple(args.connect)), scene=args.scene_name) as c:
        c.wait_for_server(30.0)
        t0 = time.monotonic()
        print(f"intruder: start {t0:.6f}, {spec.duration_s:.1f} s of motion, puts at {args.rate_hz:g} Hz", flush=True)
        k = 0
        while not stop and (args.exit_after_s is None or time.monotonic() - t0 < args.exit_after_s):
            t = time.monotonic()
            centre = spec.centre_at(t - t0)
            pts = solids_cloud([spec.solid(t - t0)], spec.spacing_m)
            pairs = [(l, args.name, args.margin_m) for l in links] if k == 0 else ()
            tq = time.monotonic()
            try:
                # its true speed bound: the barrier and the budget count on it (an undeclared re-put is 1.6 m/s)
                c.put_cloud(args.name, pts, pairs=pairs, speed_bound_m_s=spec.speed_m_s)
                ok = True
            except Exception as exc:  # a put that fails is logged; the next one tries again
                ok = False
                print(f"intruder: put failed: {exc}", file=sys.stderr, flush=True)
            log.append({"stamp_s": t, "centre_m": centre.tolist(), "put_s": time.monotonic() - tq, "ok": ok})
            k += 1
            time.sleep(max(0.0, t0 + k * period - time.monotonic()))
        try:
            c.delete_cloud(args.name)
        except Exception as exc:
            print(f"intruder: delete failed: {exc}", file=sys.stderr, flush=True)
    if args.log:
        with open(args.log, "w") as f:
            json.dump({"t0_stamp_s": t0, "spec": asdict(spec), "puts": log}, f)
    print(f"intruder: {k} puts, stopped", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="clearance-intruder", description=__doc__.splitlines()[0])
    p.add_argument("--connect", action="append", required=True, help="the server's endpoint (repeatable)")
    p.add_argument("--scene-name", required=True)
    p.add_argument("--name", default="intruder", help="the cloud's name (default intruder)")
    p.add_argument("--spec", default="{}", help="the Intrusion's fields as JSON (default the dataclass's)")
    p.add_argument("--pairs", default="", help="links to pair with it, comma-separated")
    p.add_argument("--margin-m", type=float, default=0.05, help="the pairs' safety distance (default 0.05 m)")
    p.add_argument("--rate-hz", type=float, default=10.0, help="puts per second (default 10)")
    p.add_argument("--exit-after-s", type=float, default=None, help="stop after this long (default: on SIGTERM)")
    p.add_argument("--log", default=None, help="write the puts (stamp, centre, round trip) here as JSON")
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
