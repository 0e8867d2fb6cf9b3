#!/usr/bin/env python3
"""Latency from frame capture to the setpoint leaving the socket, and the companion's CPU share.

Flies the paper scenario with the SITL at real time (648x486 frames at 10 Hz), so autopilot
time and wall time agree, and reads the companion's own measurement: for every solve on a new
frame, the autopilot time the setpoint was stamped with when it left the socket minus the
frame's capture time. A flight gives about 60 such frames, so one flight's "p99" is its
largest sample or two: the figures are taken over every frame of every flight pooled (the
per-flight table shows the spread). CPU share is the companion's process CPU time over wall
time while servoing (the largest of the flights). A second table splits the latency into the
companion's stages (``LATENCY_STAGES`` of companion/run_stats.py: camera, vision, wait, solve,
send), pooled the same way.

``--compare KEY=VALUE`` (a dotted profile key, e.g. ``servo.prepare_next_solve=false``) flies
every flight twice, as the profile is and with the change, alternating which goes first: on a
shared machine whose speed drifts by tens of percent between runs, only flights interleaved
like this compare two settings.

Last line: JSON with ``latency_ms_median``, ``latency_ms_p99`` (pooled), ``cpu_share``,
``frames`` for the profile as it is (and under ``compare`` the same for the changed one).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flightlib import PROFILE, ROOT, derived_profile, fly


@dataclass
class Pool:
    """Every frame's latency and stages over the flights of one setting."""

    name: str
    latency: list[float] = field(default_factory=list)
    stages: dict[str, list[float]] = field(default_factory=dict)
    shares: list[float] = field(default_factory=list)

    def add(self, flight: int, out: Path) -> None:
        path = out / "companion_summary.json"
        if not path.exists():
            print(f"{self.name:<10}{flight:<8}  no companion summary (see {out})")
            return
        c = json.loads(path.read_text())
        lat = np.asarray(c.get("latency_ms_samples", []), dtype=float)
        share = c.get("servo_cpu_share")
        if share is not None:
            self.shares.append(float(share))
        if lat.size == 0:
            print(f"{self.name:<10}{flight:<8}  no latency samples (see {out})")
            return
        self.latency += lat.tolist()
        for stage, values in c.get("latency_stage_samples", {}).items():
            self.stages.setdefault(stage, []).extend(values)
        print(
            f"{self.name:<10}{flight:<8}{lat.size:>8}{np.median(lat):>11.2f}"
            f"{np.percentile(lat, 99):>9.2f}{lat.max():>9.2f}{share!s:>11}"
            f"{c.get('solve_ms_median')!s:>10}"
        )

    def result(self) -> dict[str, float | int | None]:
        lat = np.asarray(self.latency)
        return {
            "latency_ms_median": round(float(np.median(lat)), 3),
            "latency_ms_p99": round(float(np.percentile(lat, 99)), 3),
            "cpu_share": max(self.shares) if self.shares else None,
            "frames": int(lat.size),
        }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_latency")
    ap.add_argument("--flights", type=int, default=6)
    ap.add_argument("--profile", type=Path, default=PROFILE, help="companion and SITL profile")
    ap.add_argument("--compare", metavar="KEY=VALUE", help="also fly with this profile change")
    args = ap.parse_args()
    variants: list[tuple[Pool, dict[str, object] | None]] = [(Pool("profile"), None)]
    if args.compare:
        key, sep, value = args.compare.partition("=")
        if not sep or not key:
            ap.error("--compare takes KEY=VALUE, e.g. servo.prepare_next_solve=false")
        parsed = yaml.safe_load(value)  # as the profile reads it: "1e-6" is a string there
        variants.append((Pool("compare"), {key: parsed}))
        print(f"compare: {key} = {parsed!r}")
    print(
        f"{'setting':<10}{'flight':<8}{'frames':>8}{'median ms':>11}{'p99 ms':>9}{'max ms':>9}"
        f"{'CPU share':>11}{'solve ms':>10}"
    )
    for i in range(args.flights):
        for pool, change in variants[i % 2 :] + variants[: i % 2]:
            out = args.out / f"flight{i}" if change is None else args.out / f"flight{i}_compare"
            profile = args.profile if change is None else derived_profile(out, change, args.profile)
            fly(out, speed=1.0, timeout_s=120, profile=profile)
            pool.add(i, out)
    if any(not pool.latency for pool, _ in variants):
        print(json.dumps({"latency_ms_median": None, "latency_ms_p99": None, "cpu_share": None}))
        return 1
    print()
    for pool, _ in variants:
        r = pool.result()
        print(
            f"pooled {pool.name}: {r['frames']} frames, median {r['latency_ms_median']:.2f} ms, "
            f"p99 {r['latency_ms_p99']:.2f} ms, max {max(pool.latency):.2f} ms"
        )
    print("goal: p99 <= 10 ms at 648x486 (SITL at real time, 10 Hz frames)")
    # Each stage's own percentiles: the tail of the sum is not the sum of the tails.
    print(f"\n{'setting':<10}{'stage':<8}{'frames':>8}{'median ms':>11}{'p90 ms':>9}{'p99 ms':>9}")
    for pool, _ in variants:
        for stage, values in pool.stages.items():
            v = np.asarray(values)
            if v.size:
                print(
                    f"{pool.name:<10}{stage:<8}{v.size:>8}{np.median(v):>11.2f}"
                    f"{np.percentile(v, 90):>9.2f}{np.percentile(v, 99):>9.2f}"
                )
    result = variants[0][0].result()
    if len(variants) > 1:
        result["compare"] = {"change": args.compare, **variants[1][0].result()}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
