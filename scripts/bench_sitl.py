#!/usr/bin/env python3
"""Real-time factor of the SITL, free-running on one core with MAVLink streaming.

Runs the `paper` scenario (hovering, bounded disturbance) unpaced for a fixed span of
simulation time, once with the camera rendering and streaming 648x486 frames at 10 Hz, once
with the camera off, and once with the camera off in 5 m/s of wind with moderate Dryden
turbulence (docs/sitl-wind.md), and reports simulated seconds per wall-clock second. Last
line: JSON with ``rtf_camera``, ``rtf_no_camera`` and ``rtf_no_camera_wind``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sitl.config import WindConfig, load_sitl_config  # noqa: E402
from sitl.sim import RunOptions, Simulation  # noqa: E402

WIND = WindConfig(steady_m_s=(3.0, 4.0, 0.0), turbulence="moderate", seed=1)


def measure(
    camera: bool, sim_seconds: float, instance: int, wind: WindConfig | None = None
) -> dict[str, float]:
    cfg = load_sitl_config(ROOT / "config" / "sitl.yaml")
    if wind is not None:
        cfg = dataclasses.replace(cfg, wind=wind)
    opts = RunOptions(
        scenario="paper",
        speed=float("inf"),
        instance=instance,
        camera=camera,
        duration_s=sim_seconds,
    )
    sim = Simulation(cfg, opts)
    cpu0 = time.process_time()
    try:
        sim.run()
    finally:
        sim.close()
    cpu = time.process_time() - cpu0
    return {
        "sim_s": sim.t,
        "wall_s": sim.wall_elapsed,
        "rtf": sim.t / sim.wall_elapsed,
        "cpu_rtf": sim.t / cpu if cpu > 0 else float("inf"),
        "frames": sim.frame_number + 1,
        "us_per_tick": sim.wall_elapsed / sim.ticks * 1e6,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-seconds", type=float, default=30.0)
    ap.add_argument("--instance", type=int, default=90)
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    rows = {
        "camera 648x486 @ 10 Hz": measure(True, args.sim_seconds, args.instance),
        "camera off": measure(False, args.sim_seconds, args.instance),
        "camera off, wind": measure(False, args.sim_seconds, args.instance, WIND),
    }
    head = ("configuration", "sim s", "wall s", "RTF", "CPU RTF", "frames", "us/tick")
    print(f"{head[0]:<24}" + "".join(f" {h:>8}" for h in head[1:]))
    for name, r in rows.items():
        print(
            f"{name:<24} {r['sim_s']:8.1f} {r['wall_s']:8.2f} {r['rtf']:8.1f} {r['cpu_rtf']:8.1f} "
            f"{r['frames']:8d} {r['us_per_tick']:8.1f}"
        )
    print("goal: >= 20x with the camera, >= 100x without (physics 250 Hz, MAVLink streams on)")
    cam, nocam = rows["camera 648x486 @ 10 Hz"], rows["camera off"]
    wind = rows["camera off, wind"]
    print(
        json.dumps(
            {
                "rtf_camera": round(cam["rtf"], 1),
                "rtf_no_camera": round(nocam["rtf"], 1),
                "rtf_no_camera_wind": round(wind["rtf"], 1),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
