"""Reliability campaign: many randomised flights of the real SITL and companion.

``scripts/campaign.py --flights N --seed S [--jobs J] [--out DIR]`` draws every flight from
the seed (initial pose, disturbance, sensor noise, camera latency and drops, faults), flies J
at a time through ``scripts/flightlib.py`` (one SITL and one companion process per flight, on
their own ``--instance`` ports, killed at a per-flight wall-clock limit), judges each flight
from the SITL's truth log and the companion's flight logs, and writes ``DIR/report.md``,
``DIR/report.json`` and PNG plots. ``--only K`` replays flight K of seed S alone.

``--wind`` flies every flight in a drawn wind as well (the same poses, disturbances and faults
otherwise) and adds a figure of the final pose error against the wind's push.

The last line printed is one JSON object: flights, passed, violations, hangs,
t_converge_s_median, t_converge_s_p95, pose_error_m_p95 (and a few more keys).

The jobs are modules beside it: ``campaign_draw`` (the draw), ``campaign_fly`` (flying one
flight, its faults), ``campaign_judge`` (judging it) and ``campaign_report`` (the report).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from campaign_draw import draw_flight, limits_from_profile
from campaign_fly import InstancePool, run_one
from campaign_judge import rejudge
from campaign_report import progress_line, write_report
from flightlib import PROFILE, ROOT

from sitl.config import load_sitl_config


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flights", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "logs" / "campaign")
    p.add_argument("--only", type=int, default=None, help="replay flight K of --seed alone")
    p.add_argument("--flight-timeout", type=float, default=90.0, help="wall s per flight")
    p.add_argument("--profile", type=Path, default=PROFILE)
    p.add_argument("--yaw-max", type=float, default=0.8, help="|initial yaw| bound (rad)")
    p.add_argument("--rejudge", action="store_true", help="judge the flights in --out again")
    p.add_argument(
        "--companion-cpu-quota",
        type=float,
        help="run each companion in a CPU quota of this fraction of one CPU (cgroup, root)",
    )
    p.add_argument("--hogs", type=int, default=0, help="busy processes beside the flights")
    p.add_argument(
        "--wind",
        action="store_true",
        help="every flight also in a drawn wind: steady (a push of up to 1 m/s^2 through the "
        "vehicle's drag), Dryden turbulence none / light / moderate, sometimes a gust",
    )
    p.add_argument(
        "--sitl-nice",
        type=int,
        default=0,
        help="the SITLs' niceness (below 0: root): a load meant for the companion leaves the "
        "simulated vehicle, whose autopilot has its own processor, alone",
    )
    args = p.parse_args(argv)

    if args.sitl_nice < 0 and os.geteuid() != 0:
        print("campaign: --sitl-nice below 0 needs root", file=sys.stderr)
        return 2
    lim = limits_from_profile(args.profile, yaw_max_rad=args.yaw_max, wind=args.wind)
    if args.rejudge:
        t0 = time.monotonic()
        fdirs = sorted(args.out.resolve().glob("flight[0-9]*"))
        results = [rejudge(d, lim) for d in fdirs if (d / "result.json").exists()]
        with contextlib.suppress(OSError, ValueError, KeyError):
            old = json.loads((args.out / "report.json").read_text())["summary"]["wall_s"]
            t0 -= old  # the campaign's wall time, not the re-judging's
        return write_report(results, args.out.resolve(), t0, args.jobs, argv)
    camera = load_sitl_config(args.profile).camera
    indices = [args.only] if args.only is not None else list(range(args.flights))
    draws = [draw_flight(args.seed, i, lim, camera) for i in indices]
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "draws.json").write_text(json.dumps([asdict(d) for d in draws], indent=1))
    pool = InstancePool()
    results: list[dict[str, Any]] = []
    t0 = time.monotonic()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
    try:
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as ex:
            futures = [
                ex.submit(
                    run_one,
                    d,
                    out,
                    lim,
                    pool,
                    args.flight_timeout,
                    args.companion_cpu_quota,
                    args.sitl_nice,
                    args.profile.resolve(),
                )
                for d in draws
            ]
            for fut in as_completed(futures):
                r = fut.result()
                results.append(r)
                print(f"flight {r['index']}: {r['outcome']} ({r['wall_s']} s)", flush=True)
                print(progress_line(len(results), len(draws), results, t0), flush=True)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    return write_report(results, out, t0, args.jobs, argv)


if __name__ == "__main__":
    sys.exit(main())
