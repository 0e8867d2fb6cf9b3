#!/usr/bin/env python3
"""The main job: the SITL and the companion fly the paper's scenario; print what the truth says.

Starts the SITL on the `paper` scenario (hovering at (-1, -0.6, -3) m, yaw -0.174 rad, bounded
disturbance w_bar = 0.015) and the companion (`companion run`), waits for the companion to
converge and hand the vehicle back (or a timeout), stops both, judges the flight from the
SITL's ground truth and writes plots. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from flightlib import ROOT, fly
from plots import write_plots

MARGIN_LEGEND = (
    "  (margin: bound - |value| over the servo, the states' true values against the paper's"
    " bounds;\n   below 0 is a violation, 0 an input on its bound: the NMPC may use the whole"
    " of U)"
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "demo")
    ap.add_argument("--speed", type=float, default=2.0, help="SITL speed (x real time)")
    ap.add_argument("--timeout", type=float, default=120.0, help="wall seconds before giving up")
    ap.add_argument("--echo", action="store_true", help="show the SITL's and companion's logs")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="passed to the SITL: a key of the profile's sitl section (estimator.enabled=false)",
    )
    ap.add_argument(
        "--autopilot", choices=("px4", "ardupilot"), default="px4", help="the SITL's personality"
    )
    args = ap.parse_args()
    t0 = time.monotonic()
    print(f"flying the paper scenario (SITL at {args.speed:g}x real time), logs in {args.out}")
    sitl_args = ("--autopilot", args.autopilot, *(a for kv in args.set for a in ("--set", kv)))
    res = fly(
        args.out, speed=args.speed, timeout_s=args.timeout, echo=args.echo, sitl_args=sitl_args
    )
    wall = time.monotonic() - t0
    v, c = res.verdict, res.companion or {}
    if v is None:
        print("no truth log: the SITL did not run", file=sys.stderr)
        return 1
    plots = write_plots(args.out / "flight.csv", args.out / "truth.csv", args.out / "plots")

    def f(x: float | None, fmt: str = ".3f") -> str:
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)

    print()
    print(f"{'result':<34} value")
    print(f"{'converged':<34} {v.converged}")
    print(f"{'time to converge (s, sim)':<34} {f(v.t_converge_s, '.2f')}")
    print(f"{'final pose error (m)':<34} {f(v.final_pose_error_m)}")
    print(f"{'final yaw error (rad)':<34} {f(v.final_yaw_error_rad, '.4f')}")
    print(f"{'final |s - s*| (truth)':<34} {f(v.final_s_error, '.4f')}")
    for name, m in v.min_state_margin_by.items():
        print(f"{'min margin to bound ' + name:<34} {m:.4f}")
    for name, m in v.min_input_margin_by.items():
        print(f"{'min margin to bound ' + name:<34} {m:.4f}")
    print(MARGIN_LEGEND)
    print(
        f"{'target always in view (truth)':<34} {v.target_always_in_view} "
        f"(closest to the edge: {v.min_edge_px:.1f} px)"
    )
    print(
        f"{'solve time median / p99 (ms)':<34} {c.get('solve_ms_median')} / {c.get('solve_ms_p99')}"
    )
    print(
        f"{'frames used / received / dropped':<34} {c.get('frames_valid')} / {c.get('frames')} / "
        f"{c.get('frames_dropped')}"
    )
    final = f"{res.companion_exit} / {c.get('state')} ({c.get('reason')})"
    print(f"{'companion exit / final state':<34} {final}")
    print(f"{'wall time (s)':<34} {wall:.1f}")
    for note in res.notes:
        print(f"note: {note}")
    print(
        "plots: "
        + ", ".join(str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p) for p in plots)
    )
    out = {
        "converged": v.converged,
        "t_converge_s": None if v.t_converge_s is None else round(v.t_converge_s, 3),
        "final_pose_error_m": round(v.final_pose_error_m, 4),
        "final_yaw_error_rad": round(v.final_yaw_error_rad, 5),
        "min_state_margin": round(v.min_state_margin, 5),
        "min_input_margin": round(v.min_input_margin, 5)
        if math.isfinite(v.min_input_margin)
        else None,
        "target_always_in_view": v.target_always_in_view,
        "solve_ms_median": c.get("solve_ms_median"),
        "solve_ms_p99": c.get("solve_ms_p99"),
    }
    print(json.dumps(out))
    return 0 if v.converged and not res.hung else 1


if __name__ == "__main__":
    sys.exit(main())
