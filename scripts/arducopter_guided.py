#!/usr/bin/env python3
"""GUIDED velocity setpoints with an acceleration feed-forward against the SITL's ArduCopter.

ArduCopter integrates a velocity setpoint's feed-forward into the velocity itself, so what the
companion sends decides how fast the vehicle flies. A stand-in for the NMPC (an outer loop at
the companion's 0.1 s interval: acceleration up to 2.25 m/s^2 toward a point 3 m north, the
velocity target capped at 0.49 m/s per axis by :func:`velocity_target`, re-streamed by the link
at 20 Hz) flies the same leg four ways:

- ``end+ff``: the velocity due at the end of the interval with the feed-forward (what the
  companion sent ArduCopter before, and still sends PX4);
- ``velocity``: the velocity due at the end of the interval, no feed-forward;
- ``now+ff``: at every send the velocity of the moment, ``v_due - a (due - elapsed)``, with
  the NMPC's feed-forward ``a`` (each interval restarts from the measured velocity);
- ``line``: what the link sends ArduCopter now (``companion.link.arducopter.VelocityLine``):
  the velocity of the moment on the line from where the last line has brought ArduCopter's
  target to the velocity due, that line's slope as the feed-forward.

Table: peak horizontal speed (m/s) against the 0.49 m/s cap, time to cover 90 % of the leg
(s), overshoot past the point (m). Last line: JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from sitl_process import PROFILE, running_sitl  # noqa: E402

from companion.control.setpoints import rz, velocity_target  # noqa: E402
from companion.link import (  # noqa: E402
    FlightMode,
    MavlinkLink,
    VelocitySetpoint,
    load_link_config,
    with_instance,
)
from companion.rotations import yaw_of  # noqa: E402

DELTA_S = 0.1  # the NMPC's interval (autopilot s)
V_MAX = np.array([0.49, 0.49, 0.3])  # m/s per V axis, as the measured flight's bound
H_MAX = np.array([2.25, 2.25, 1.0])  # m/s^2, the largest feed-forward measured
LEG_M = 3.0
GAINS = (3.0, 2.5)  # outer loop: h = kp (goal - p) - kd v, saturated (1/s^2, 1/s)
VARIANTS = ("end+ff", "velocity", "now+ff", "line")
STREAM_S = 0.05  # the link's re-send period (20 Hz), emulated for now+ff


def outer_loop_setpoint(
    p: np.ndarray, v_ned: np.ndarray, yaw: float, goal: np.ndarray, variant: str
) -> VelocitySetpoint:
    """The stand-in NMPC's setpoint for position ``p`` (m, NED), velocity (m/s, NED), yaw."""
    kp, kd = GAINS
    v_v = rz(yaw).T @ v_ned
    h = np.clip(rz(yaw).T @ (kp * (goal - p)) - kd * v_v, -H_MAX, H_MAX)
    target = velocity_target(h, 0.0, yaw, v_v, DELTA_S, V_MAX)
    v = tuple(float(c) for c in target.v_ned)
    a = tuple(float(c) for c in target.accel_ned)
    if variant == "velocity":
        return VelocitySetpoint(v, None, 0.0)  # type: ignore[arg-type]
    due = DELTA_S if variant in ("now+ff", "line") else None
    return VelocitySetpoint(v, a, 0.0, due_in_s=due)  # type: ignore[arg-type]


async def send_now_plus_ff(link: MavlinkLink, sp: VelocitySetpoint) -> None:
    """Emulate ``now+ff`` over one interval: the velocity of the moment at every re-send."""
    assert sp.accel_ned is not None
    k = 0
    while k * STREAM_S < DELTA_S - 1e-9:
        left = DELTA_S - k * STREAM_S
        v = tuple(vc - ac * left for vc, ac in zip(sp.v_ned, sp.accel_ned, strict=True))
        link.set_setpoint(VelocitySetpoint(v, sp.accel_ned, 0.0))  # type: ignore[arg-type]
        await link.sleep_autopilot(STREAM_S)
        k += 1


async def fly_leg(link: MavlinkLink, variant: str, seconds: float = 8.0) -> dict[str, float]:
    """Fly the leg (the link already in GUIDED or able to start it); figures of the leg."""
    s = link.state
    assert s.position_ned is not None and s.attitude is not None
    start = np.array(s.position_ned, dtype=float)
    goal = start + np.array([LEG_M, 0.0, 0.0])
    peak = 0.0
    t90: float | None = None
    furthest = 0.0
    t0 = link.autopilot_time_us() or 0
    samples: list[tuple[float, float]] = []

    async def sample() -> None:
        while True:
            v = s.velocity_ned
            if v is not None:
                samples.append((time.monotonic(), math.hypot(v[0], v[1])))
            await link.sleep_autopilot(0.02)

    sampler = asyncio.get_running_loop().create_task(sample())
    try:
        started = False
        while ((link.autopilot_time_us() or 0) - t0) / 1e6 < seconds:
            p = np.array(s.position_ned, dtype=float)
            v = np.array(s.velocity_ned, dtype=float)
            yaw = yaw_of(s.attitude.q)
            sp = outer_loop_setpoint(p, v, yaw, goal, variant)
            emulate = variant == "now+ff" and sp.accel_ned is not None and started
            if not emulate:
                link.set_setpoint(
                    dataclasses.replace(sp, due_in_s=None) if variant == "now+ff" else sp
                )
            if not started:
                await link.start_offboard()
                started = True
            done = p[0] - start[0]
            furthest = max(furthest, done)
            if t90 is None and done >= 0.9 * LEG_M:
                t90 = ((link.autopilot_time_us() or 0) - t0) / 1e6
            if emulate:
                await send_now_plus_ff(link, sp)
            else:
                await link.sleep_autopilot(DELTA_S)
    finally:
        sampler.cancel()
        await asyncio.gather(sampler, return_exceptions=True)
    peak = max((sp for _, sp in samples), default=0.0)
    link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
    await link.sleep_autopilot(2.0)
    return {
        "peak_speed_m_s": round(peak, 3),
        "t90_s": round(t90, 2) if t90 is not None else math.nan,
        "overshoot_m": round(max(0.0, furthest - LEG_M), 3),
    }


async def flights(
    sitl, variants: tuple[str, ...], seconds: float, guid_options: int | None = None
) -> dict[str, dict]:
    cfg = dataclasses.replace(
        with_instance(load_link_config(PROFILE), sitl.instance), autopilot="auto"
    )
    link = MavlinkLink(cfg)
    out: dict[str, dict] = {}
    try:
        await link.connect()
        await link.wait_healthy(10.0)
        if guid_options is not None:
            await link.set_param("GUID_OPTIONS", float(guid_options), int32=True)
        await link.arm()
        await link.takeoff(3.0)
        for variant in variants:
            out[variant] = await fly_leg(link, variant, seconds)
            await link.hold()
            await link.wait_mode(FlightMode.HOLD, 5.0)
        await link.land()
    finally:
        await link.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", type=float, default=5.0, help="SITL speed (x real time)")
    ap.add_argument("--seconds", type=float, default=8.0, help="sim seconds per leg")
    ap.add_argument("--guid-options", type=int, help="set GUID_OPTIONS to this after connect")
    args = ap.parse_args()
    with running_sitl("--no-camera", "--autopilot", "ardupilot", speed=args.speed) as sitl:
        job = flights(sitl, VARIANTS, args.seconds, args.guid_options)
        res = asyncio.run(asyncio.wait_for(job, 300.0))
    print(f"{'sent to ArduCopter':<12} {'peak m/s':>9} {'cap m/s':>8} {'t90 s':>6} {'over m':>7}")
    for name, r in res.items():
        print(
            f"{name:<12} {r['peak_speed_m_s']:>9.3f} {V_MAX[0]:>8.2f} {r['t90_s']:>6.2f}"
            f" {r['overshoot_m']:>7.3f}"
        )
    print(json.dumps({"cap_m_s": float(V_MAX[0]), "sitl_speed": args.speed, **res}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
