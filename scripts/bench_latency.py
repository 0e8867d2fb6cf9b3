#!/usr/bin/env python3
"""Latency from frame capture to the setpoint leaving the socket, and the companion's CPU share.

Flies the paper scenario with the SITL at real time (648x486 frames at 10 Hz), so autopilot
time and wall time agree, and reads the companion's own measurement: for every solve on a new
frame, the autopilot time the setpoint was stamped with when it left the socket minus the
frame's capture time. A flight gives about 60 such frames, so one flight's "p99" is its
largest sample or two: the figures are taken over every frame of every flight pooled (the
per-flight table shows the spread). CPU share is the companion's process CPU time over wall
time while servoing (the largest of the flights). A second table splits the latency into the
companion's stages (``LATENCY_STAGES`` of companion/daemon.py: camera, vision, wait, solve,
send), pooled the same way. Last line: JSON with ``latency_ms_median``,
``latency_ms_p99`` (pooled), ``cpu_share``, ``frames``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flightlib import PROFILE, ROOT, fly


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_latency")
    ap.add_argument("--flights", type=int, default=6)
    ap.add_argument("--profile", type=Path, default=PROFILE, help="companion and SITL profile")
    args = ap.parse_args()
    print(
        f"{'flight':<8}{'frames':>8}{'median ms':>11}{'p99 ms':>9}{'max ms':>9}"
        f"{'CPU share':>11}{'solve ms':>10}"
    )
    pooled: list[float] = []
    stages: dict[str, list[float]] = {}
    shares: list[float] = []
    for i in range(args.flights):
        out = args.out / f"flight{i}"
        fly(out, speed=1.0, timeout_s=120, profile=args.profile)
        path = out / "companion_summary.json"
        if not path.exists():
            print(f"{i:<8}  no companion summary (see {out})")
            continue
        c = json.loads(path.read_text())
        lat = np.asarray(c.get("latency_ms_samples", []), dtype=float)
        share = c.get("servo_cpu_share")
        if share is not None:
            shares.append(float(share))
        if lat.size == 0:
            print(f"{i:<8}  no latency samples (see {out})")
            continue
        pooled += lat.tolist()
        for name, values in c.get("latency_stage_samples", {}).items():
            stages.setdefault(name, []).extend(values)
        print(
            f"{i:<8}{lat.size:>8}{np.median(lat):>11.2f}{np.percentile(lat, 99):>9.2f}"
            f"{lat.max():>9.2f}{share!s:>11}{c.get('solve_ms_median')!s:>10}"
        )
    if not pooled:
        print(json.dumps({"latency_ms_median": None, "latency_ms_p99": None, "cpu_share": None}))
        return 1
    lat = np.asarray(pooled)
    med, p99 = float(np.median(lat)), float(np.percentile(lat, 99))
    print(
        f"pooled  {lat.size:>8}{med:>11.2f}{p99:>9.2f}{lat.max():>9.2f}\n"
        "goal: p99 <= 10 ms at 648x486 (SITL at real time, 10 Hz frames)"
    )
    # Each stage's own percentiles: the tail of the sum is not the sum of the tails.
    print(f"\n{'stage':<8}{'frames':>8}{'median ms':>11}{'p90 ms':>9}{'p99 ms':>9}")
    for name, values in stages.items():
        v = np.asarray(values)
        if v.size:
            print(
                f"{name:<8}{v.size:>8}{np.median(v):>11.2f}{np.percentile(v, 90):>9.2f}"
                f"{np.percentile(v, 99):>9.2f}"
            )
    result = {
        "latency_ms_median": round(med, 3),
        "latency_ms_p99": round(p99, 3),
        "cpu_share": max(shares) if shares else None,
        "frames": int(lat.size),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
