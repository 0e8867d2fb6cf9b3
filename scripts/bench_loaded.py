"""The companion starved of CPU: a campaign per load setting, violations on the truth.

    PYTHONPATH=. .venv/bin/python scripts/bench_loaded.py [--flights 40] [--seed 3] [--jobs 2]
        [--settings none,hog1,hog2,quota50,quota30] [--out logs/loaded] [--rejudge]

A companion computer is never idle (camera drivers, logging, other processes), and a
Raspberry-Pi-class CPU is several times slower than a desktop's. Each setting flies the same
seeded campaign (``scripts/campaign.py``): ``none`` as it is; ``hogN`` with N busy processes
beside the flights (on 2 cores: 1 or 2 of them taken); ``quotaP`` with each companion in a CPU
quota of P % of one CPU's real time (a cgroup: root). The campaign flies its SITL at ``SPEED``
times real time, and the companion's work per second of flight does not change with the speed: P
% of real time is a cgroup quota of ``SPEED`` x P % of the wall clock (a 30 % quota at 2x
starves it as a 15 % quota would a real vehicle's companion). The hogs are not scaled: at 2x a
busy core starves the companion twice as hard as it would in flight. Every setting runs the
SITLs at niceness ``SITL_NICE`` (root): on a vehicle the load cannot slow the autopilot or the
camera. The table gives per setting the flights, those that crossed a bound on the truth within
w_bar (violations), the late solves, the ticks that found the solver still busy, the ticks whose
state was too old to solve on and the holds (summed over the flights), the frames' age at the
tick (p95) and the frame-to-setpoint latency (p99 of the flights' p99s). The last line is one
JSON object: ``violations_loaded`` (over every setting but ``none``), and per setting.
``--rejudge`` judges the flights already in ``--out`` again, flying none.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SPEED = 2.0  # the campaign's SITL speed, campaign_fly.SPEED (a test keeps the two equal)
QUOTAS = {"quota50": 0.5, "quota30": 0.3}  # of one CPU's real time
# Every setting runs the SITLs at this niceness: the load is the companion's; the simulated
# vehicle's autopilot and camera have processors of their own.
SITL_NICE = -10
SETTINGS = {
    "none": [],
    "hog1": ["--hogs", "1"],
    "hog2": ["--hogs", "2"],
    **{k: ["--companion-cpu-quota", f"{q * SPEED:g}"] for k, q in QUOTAS.items()},
}


def _flight_figures(fdir: Path) -> dict[str, Any]:
    """Late solves, busy ticks, stale ticks, holds, latency p99 and the frame ages of one
    flight's companion runs."""
    late = busy = stale = holds = 0
    latency: list[float] = []
    ages: list[float] = []
    for summary in fdir.rglob("companion_summary.json"):
        doc = json.loads(summary.read_text())
        late += int(doc.get("late_solves", 0))
        busy += int(doc.get("busy_ticks", 0))
        stale += int(doc.get("stale_ticks", 0))
        holds += int(doc.get("holds", 0))
        if math.isfinite(doc.get("latency_ms_p99", math.nan)):
            latency.append(doc["latency_ms_p99"])
    for log in fdir.rglob("flight.csv"):
        with log.open(newline="") as fh:
            for row in csv.DictReader(fh):
                if row.get("state") == "servoing" and row.get("feature_age_s"):
                    age = float(row["feature_age_s"])
                    if math.isfinite(age):
                        ages.append(age)
    return {
        "late": late,
        "busy": busy,
        "stale": stale,
        "holds": holds,
        "latency_p99": latency,
        "ages": ages,
    }


def run_setting(name: str, args: argparse.Namespace) -> dict[str, Any]:
    out = args.out / name
    cmd = [
        sys.executable, str(ROOT / "scripts" / "campaign.py"), "--flights", str(args.flights),
        "--seed", str(args.seed), "--jobs", str(args.jobs), "--out", str(out),
        *(["--rejudge"] if args.rejudge else [*SETTINGS[name], "--sitl-nice", str(SITL_NICE)]),
    ]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    lines = proc.stdout.strip().splitlines()
    if not lines or not lines[-1].startswith("{"):
        raise RuntimeError(f"campaign ({name}) printed no summary:\n{proc.stderr[-2000:]}")
    summary = json.loads(lines[-1])
    counts = dict.fromkeys(("late", "busy", "stale", "holds"), 0)
    ages: list[float] = []
    latency: list[float] = []
    for fdir in sorted(out.glob("flight[0-9]*")):
        fig = _flight_figures(fdir)
        for key in counts:
            counts[key] += fig[key]
        ages += fig["ages"]
        latency += fig["latency_p99"]
    return {
        "setting": name,
        "flights": summary["flights"],
        "within_w_bar": summary.get("within_w_bar"),
        "violations": summary["violations"],
        "passed": summary["passed"],
        "hangs": summary["hangs"],
        "late_solves": counts["late"],
        "busy_ticks": counts["busy"],
        "stale_ticks": counts["stale"],
        "holds": counts["holds"],
        "frame_age_p95_s": round(float(np.percentile(ages, 95)), 3) if ages else None,
        "latency_p99_ms": round(float(np.percentile(latency, 99)), 1) if latency else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flights", type=int, default=40)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--settings", default=",".join(SETTINGS))
    p.add_argument("--out", type=Path, default=ROOT / "logs" / "loaded")
    p.add_argument("--rejudge", action="store_true", help="judge the flights in --out again")
    args = p.parse_args(argv)
    names = [s.strip() for s in args.settings.split(",") if s.strip()]
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        print(f"bench_loaded: unknown setting {unknown[0]} (have {', '.join(SETTINGS)})")
        return 2
    rows = []
    for name in names:
        rows.append(run_setting(name, args))
        r = rows[-1]
        quota = f" (cgroup quota {QUOTAS[name] * SPEED:.0%})" if name in QUOTAS else ""
        print(f"{name}{quota}: {r['violations']} violations of {r['flights']}", flush=True)
    head = ("setting", "flights", "violations", "passed", "hangs", "late solves", "busy ticks",
            "stale ticks", "holds", "frame age p95 s", "latency p99 ms")  # fmt: skip
    keys = ("setting", "flights", "violations", "passed", "hangs", "late_solves", "busy_ticks",
            "stale_ticks", "holds", "frame_age_p95_s", "latency_p99_ms")  # fmt: skip
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(str(r[k]) for k in keys))
    loaded = [r for r in rows if r["setting"] != "none"]
    print(
        json.dumps(
            {
                "violations_loaded": sum(r["violations"] for r in loaded),
                "flights_loaded": sum(r["flights"] for r in loaded),
                "by_setting": {r["setting"]: r for r in rows},
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
