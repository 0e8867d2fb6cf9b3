#!/usr/bin/env python3
"""The SITL's estimator errors in flight, per preset, beside what real autopilots showed.

Flies the real Simulation in-process (camera off, no companion) through what the errors were
measured on: standing on the ground, a takeoff to 3 m, OFFBOARD zero velocity for 5 s, a
90 deg yaw and back, a push to 2 m/s north and the stop, and hovering to 61 s after boot.
Every error is estimate minus truth (altitude: how far the estimate is above it). Columns: the
``px4_sih`` and ``ardupilot`` presets (median over seeds), ``enabled: false``, and the figures
PX4 SIH (EKF2) and ArduCopter SITL showed against their own truth. Last line: JSON, per preset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from flightlib import free_instance  # noqa: E402

from sitl.autopilot.quat import euler_of  # noqa: E402
from sitl.config import load_sitl_config  # noqa: E402
from sitl.sim import RunOptions, Simulation  # noqa: E402

NAN = math.nan
MASK_VELOCITY_YAW = 0b0000_1001_1100_0111  # velocity and yaw (MAVSDK's set_velocity_ned)
OFFBOARD = (6, 0)
# What the real ones showed (as measured against their own truth on this machine).
REAL = {
    "heading_after_90deg_rad": ("0.04-0.15", "< 0.02"),
    "heading_after_yaw_rad": ("0.04-0.15", "< 0.02"),
    "tilt_max_rad": ("<= 0.03", "-"),
    "velocity_transient_max_m_s": ("<= 0.4", "< 0.06"),
    "velocity_standing_m_s": ("0.1-0.3", "< 0.06"),
    "hold_drift_5s_m": ("~1", "-"),
    "altitude_high_first_15s_m": ("0.5-0.8", "~0.06"),
    "altitude_high_after_60s_m": ("~0", "-"),
    "position_max_m": ("GPS-like", "~0.05"),
}


class Flight:
    """One scripted flight on the autopilot's API, recording the estimate's error."""

    def __init__(self, enabled: bool, preset: str, seed: int) -> None:
        base = load_sitl_config(ROOT / "config" / "sitl.yaml")
        est = dataclasses.replace(base.estimator, enabled=enabled, preset=preset, seed=seed)
        cfg = dataclasses.replace(base, estimator=est)
        opts = RunOptions(scenario="ground", speed=math.inf, instance=free_instance(), camera=False)
        self.sim = Simulation(cfg, opts)
        self.ap = self.sim.autopilot
        self.sp: tuple[tuple[float, float, float], float] | None = None  # velocity, yaw

    def run(self, seconds: float) -> list[dict[str, float]]:
        """Step ``seconds`` of sim time (streaming the OFFBOARD setpoint at 20 Hz, if any)."""
        sim, rows = self.sim, []
        for k in range(round(seconds / sim.dt)):
            if self.sp is not None and k % 12 == 0:
                vel, yaw = self.sp
                self.ap.setpoint_local_ned(
                    sim.t, 1, MASK_VELOCITY_YAW, (NAN,) * 3, vel, (NAN,) * 3, yaw, NAN
                )
            v_before = sim.vehicle.velocity_ned
            sim.step()
            e, v = sim.estimate, sim.vehicle
            ae, at = euler_of(e.q), euler_of(v.quaternion)
            rows.append(
                {
                    "t": sim.t,
                    "dx": e.position_ned[0] - v.position_ned[0],
                    "dy": e.position_ned[1] - v.position_ned[1],
                    "above": v.position_ned[2] - e.position_ned[2],
                    "dv": math.dist(e.velocity_ned, v.velocity_ned),
                    "dvh": math.hypot(
                        e.velocity_ned[0] - v.velocity_ned[0], e.velocity_ned[1] - v.velocity_ned[1]
                    ),
                    "dyaw": math.remainder(ae[2] - at[2], math.tau),
                    "tilt": math.hypot(ae[0] - at[0], ae[1] - at[1]),
                    "a": math.dist(v.velocity_ned, v_before) / sim.dt,
                    "x": v.position_ned[0],
                    "y": v.position_ned[1],
                    "ve": math.hypot(e.velocity_ned[0], e.velocity_ned[1]),
                }
            )
        return rows

    def close(self) -> None:
        self.sim.close()


def fly(enabled: bool, preset: str, seed: int) -> dict[str, float]:
    f = Flight(enabled, preset, seed)
    ap = f.ap
    try:
        standing = f.run(3.0)
        ap.command_arm(f.sim.t, True, False)
        ap.command_takeoff(f.sim.t, NAN, 0.0)
        climb = f.run(8.0)
        f.sp = ((0.0, 0.0, 0.0), 0.0)
        f.run(0.5)
        ap.command_set_mode(f.sim.t, *OFFBOARD)
        f.run(1.0)
        hold = f.run(5.0)  # zero velocity
        f.sp = ((0.0, 0.0, 0.0), math.pi / 2)  # a 90 deg yaw
        quarter = f.run(3.0)
        f.sp = ((0.0, 0.0, 0.0), 0.0)  # and back
        back = f.run(4.0)
        f.sp = ((2.0, 0.0, 0.0), 0.0)  # a push to 2 m/s north
        push = f.run(4.0)
        f.sp = ((0.0, 0.0, 0.0), 0.0)  # and the stop
        stop = f.run(4.0)
        rest = f.run(max(0.0, 61.0 - f.sim.t))
    finally:
        f.close()
    flying = climb + hold + quarter + back + push + stop + rest
    t0 = climb[0]["t"]
    first = [r for r in flying if r["t"] - t0 <= 15.0]
    return {
        "heading_after_90deg_rad": abs(quarter[-1]["dyaw"]),
        "heading_after_yaw_rad": max(abs(r["dyaw"]) for r in back),
        "tilt_max_rad": max(r["tilt"] for r in flying),
        "velocity_transient_max_m_s": max(r["dvh"] for r in push + stop),
        "acceleration_max_m_s2": max(r["a"] for r in push + stop),
        "velocity_standing_m_s": sum(r["dvh"] for r in standing) / len(standing),
        "hold_drift_5s_m": math.hypot(hold[-1]["x"] - hold[0]["x"], hold[-1]["y"] - hold[0]["y"]),
        "hold_estimate_speed_m_s": sum(r["ve"] for r in hold) / len(hold),
        "altitude_high_first_15s_m": sum(r["above"] for r in first) / len(first),
        "altitude_high_after_60s_m": rest[-1]["above"],
        "position_max_m": max(math.hypot(r["dx"], r["dy"]) for r in flying),
    }


def median_of(seeds: range, enabled: bool, preset: str) -> dict[str, float]:
    runs = [fly(enabled, preset, seed) for seed in seeds]
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="flights per preset (seeds 1..N)")
    args = ap.parse_args()
    seeds = range(1, args.seeds + 1)
    print(f"median over the estimator's seeds {seeds.start}..{seeds.stop - 1}")
    runs = {
        "px4_sih": median_of(seeds, True, "px4_sih"),
        "ardupilot": median_of(seeds, True, "ardupilot"),
        "off": median_of(range(1, 2), False, "auto"),
    }
    head = ("error (estimate - truth)", "px4_sih", "ardupilot", "off", "PX4 SIH", "ArduCopter")
    print(f"{head[0]:<30}" + "".join(f" {h:>10}" for h in head[1:]))
    for name in runs["px4_sih"]:
        real = REAL.get(name, ("", ""))
        vals = "".join(f" {runs[p][name]:10.3f}" for p in runs)
        print(f"{name:<30}{vals} {real[0]:>10} {real[1]:>10}")
    print(json.dumps({p: {k: round(v, 4) for k, v in r.items()} for p, r in runs.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
