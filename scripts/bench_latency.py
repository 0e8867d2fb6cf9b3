#!/usr/bin/env python3
"""Latency from frame capture to the setpoint leaving the socket, and the companion's CPU share.

Flies the paper scenario with the SITL at real time (648x486 frames at 10 Hz), so autopilot
time and wall time agree, and reads the companion's own measurement: for every solve on a new
frame, the autopilot time the setpoint was stamped with when it left the socket minus the
frame's capture time. CPU share is the companion's process CPU time over wall time while
servoing. Last line: JSON with ``latency_ms_median``, ``latency_ms_p99``, ``cpu_share``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flightlib import ROOT, fly


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_latency")
    ap.add_argument("--flights", type=int, default=2)
    args = ap.parse_args()
    rows = []
    for i in range(args.flights):
        res = fly(args.out / f"flight{i}", speed=1.0, timeout_s=120)
        c = res.companion or {}
        rows.append(
            (
                c.get("latency_ms_median"),
                c.get("latency_ms_p99"),
                c.get("servo_cpu_share"),
                c.get("solves"),
                c.get("solve_ms_median"),
            )
        )
    print(
        f"{'flight':<8}{'latency median ms':>18}{'latency p99 ms':>16}{'CPU share':>11}"
        f"{'solves':>8}{'solve ms':>10}"
    )
    for i, r in enumerate(rows):
        print(f"{i:<8}{r[0]!s:>18}{r[1]!s:>16}{r[2]!s:>11}{r[3]!s:>8}{r[4]!s:>10}")
    print("goal: p99 <= 10 ms at 648x486 (SITL at real time, 10 Hz frames)")
    ok = [r for r in rows if r[0] is not None]
    med = max(r[0] for r in ok) if ok else None
    p99 = max(r[1] for r in ok) if ok else None
    cpu = max(r[2] for r in ok if r[2] is not None) if ok else None
    print(json.dumps({"latency_ms_median": med, "latency_ms_p99": p99, "cpu_share": cpu}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
