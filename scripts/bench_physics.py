"""Benchmark of the SITL's physics + autopilot: cost per step and controller figures.

Run from the repository root (not a test; pytest does not collect it):

    PYTHONPATH=. .venv/bin/python tests/sitl/bench_physics.py [--seconds 100]

Prints two tables (cost of one 250 Hz physics step with the autopilot, per scenario; step
responses of the controllers) and, as its last line, one JSON object with the figures.
Timings are wall-clock on one core and noisy on a shared machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

from sitl.autopilot import Autopilot
from sitl.autopilot.params import default_values
from sitl.autopilot.quat import euler_of, from_euler
from sitl.config import (
    AutopilotConfig,
    DisturbanceConfig,
    SensorNoiseConfig,
    VehicleConfig,
    WindConfig,
)
from sitl.vehicle import Quadrotor, Sensors, make_disturbance, make_wind

DT = 1.0 / 250.0
PAPER_W = DisturbanceConfig(type="bounded_random", w_bar=0.015, hold_s=0.5, seed=7)
# 5 m/s of air with moderate Dryden turbulence (docs/sitl-wind.md), the airspeed the vehicle's
WINDY = WindConfig(steady_m_s=(3.0, 4.0, 0.0), turbulence="moderate", seed=1)


class World:
    def __init__(
        self, ap_cfg=None, noise=None, dist=PAPER_W, pos=(-1.0, -0.6, -3.0), yaw=-0.174, wind=None
    ):
        vc = VehicleConfig()
        self.veh = Quadrotor(vc, pos, yaw, hovering=True)
        self.ap = Autopilot(ap_cfg or AutopilotConfig(), vc, default_values(), lambda s, t: None)
        self.sens = Sensors(noise or SensorNoiseConfig())
        self.dist = make_disturbance(dist)
        self.air = make_wind(wind or WindConfig())
        self.ap.start_airborne(0.0, pos, yaw)
        self.t = 0.0
        self.est = self.sens.measure(self.veh)

    def step(self) -> None:
        m = self.ap.update(self.t, self.est)
        v = self.veh
        v.step(
            DT,
            m,
            self.dist.accel_ned(self.t),
            self.air.update(self.t, v.position_ned, v.velocity_ned),
        )
        self.t += DT
        self.est = self.sens.measure(self.veh)

    def offboard(self, send) -> None:
        for _ in range(125):
            send()
            self.step()
        send()
        assert self.ap.command_set_mode(self.t, 6, 0) == 0


# ---------------------------------------------------------------- cost per step


def _senders(w: World):
    hover = w.veh.hover_throttle
    q = from_euler(math.radians(3.0), 0.0, -0.174)

    def velocity():
        s = w.t
        w.ap.setpoint_local_ned(
            s, 1, 1031, (0.0,) * 3, (0.3 * math.sin(s), 0.0, 0.0), (0.3 * math.cos(s), 0, 0), 0, 0
        )

    def attitude():
        w.ap.setpoint_attitude(w.t, 3, q, (0.0, 0.0, 0.05), hover / math.cos(math.radians(3.0)))

    return {"velocity": velocity, "attitude": attitude}


def time_scenario(name: str, seconds: float) -> dict[str, float]:
    ap_cfg = None
    noise = None
    if name == "hold, inner loop 100 Hz":
        ap_cfg = dataclasses.replace(AutopilotConfig(), control_rate_hz=100.0)
    if name == "hold, sensor noise":
        noise = SensorNoiseConfig(attitude_rad=0.002, rate_rad_s=0.01, velocity_m_s=0.02)
    w = World(ap_cfg=ap_cfg, noise=noise, wind=WINDY if name.startswith("hold, wind") else None)
    send = None
    if name.startswith("offboard"):
        send = _senders(w)[name.split()[1].split("+")[0]]
        w.offboard(send)
    n = round(seconds / DT)
    every = 12  # setpoints at about 20 Hz, as MAVSDK streams them
    for k in range(500):  # warm-up: caches, the CPU governor
        if send is not None and k % every == 0:
            send()
        w.step()
    # plain run: the figure that matters
    t0 = time.perf_counter()
    for k in range(n):
        if send is not None and k % every == 0:
            send()
        w.step()
    total = time.perf_counter() - t0
    # instrumented run: where the time goes
    pc = time.perf_counter_ns
    t_veh = t_ap = t_rest = 0
    veh, ap, sens, dist, air = w.veh, w.ap, w.sens, w.dist, w.air
    for k in range(n):
        if send is not None and k % every == 0:
            send()
        a = pc()
        m = ap.update(w.t, w.est)
        b = pc()
        accel = dist.accel_ned(w.t)
        wind = air.update(w.t, veh.position_ned, veh.velocity_ned)
        c = pc()
        veh.step(DT, m, accel, wind)
        d = pc()
        w.t += DT
        w.est = sens.measure(veh)
        e = pc()
        t_ap += b - a
        t_veh += d - c
        t_rest += (c - b) + (e - d)
    return {
        "us_per_step": 1e6 * total / n,
        "us_vehicle": t_veh / 1e3 / n,
        "us_autopilot": t_ap / 1e3 / n,
        "us_sensors_wind": t_rest / 1e3 / n,
        "realtime_x": seconds / total,
    }


# ---------------------------------------------------------------- controller figures


def _step(samples, final):
    t10 = next(t for t, v in samples if v >= 0.1 * final)
    t90 = next(t for t, v in samples if v >= 0.9 * final)
    peak = max(v for _, v in samples)
    return t90 - t10, 100.0 * (peak - final) / final


def attitude_step(axis: int, deg: float, rate_hz: float = 250.0) -> tuple[float, float]:
    ap_cfg = dataclasses.replace(AutopilotConfig(), control_rate_hz=rate_hz)
    w = World(ap_cfg=ap_cfg, dist=DisturbanceConfig(), pos=(0.0, 0.0, -3.0), yaw=0.0)
    hover = w.veh.hover_throttle
    w.offboard(lambda: w.ap.setpoint_attitude(w.t, 7, (1.0, 0, 0, 0), (0, 0, 0), hover))
    ang = [0.0, 0.0, 0.0]
    ang[axis] = math.radians(deg)
    q = from_euler(*ang)
    thr = hover / math.cos(ang[0]) / math.cos(ang[1])
    t0, samples = w.t, []
    for _ in range(round(3.0 / DT)):
        w.ap.setpoint_attitude(w.t, 7, q, (0, 0, 0), thr)
        w.step()
        samples.append((w.t - t0, euler_of(w.veh.quaternion)[axis]))
    return _step(samples, ang[axis])


def velocity_step() -> tuple[float, float, float]:
    w = World(dist=DisturbanceConfig(), pos=(0.0, 0.0, -3.0), yaw=0.0)

    def send(v):
        w.ap.setpoint_local_ned(w.t, 1, 2503, (0,) * 3, (v, 0.0, 0.0), (0,) * 3, 0.0, 0.0)

    w.offboard(lambda: send(0.0))
    t0, samples = w.t, []
    for _ in range(round(10.0 / DT)):
        send(1.0)
        w.step()
        samples.append((w.t - t0, w.veh.velocity_ned[0]))
    rise, over = _step(samples, 1.0)
    settle = max(t for t, v in samples if abs(v - 1.0) > 0.05)
    return rise, over, settle


def hold_deviation(seconds: float = 60.0) -> float:
    w = World()
    start = w.veh.position_ned
    worst = 0.0
    for _ in range(round(seconds / DT)):
        w.step()
        worst = max(worst, math.dist(w.veh.position_ned, start))
    return worst


def accel_ff_lag() -> float:
    """Delay (s) between commanded acceleration feed-forward and the vehicle's acceleration."""
    w = World(dist=DisturbanceConfig(), pos=(0.0, 0.0, -3.0), yaw=0.0)
    om, amp = 2.0 * math.pi / 4.0, 0.8

    def send(s):
        a = amp * math.sin(om * s)
        v = amp / om * (1.0 - math.cos(om * s))
        w.ap.setpoint_local_ned(w.t, 1, 1031, (0,) * 3, (v, 0, 0), (a, 0, 0), 0.0, 0.0)

    w.offboard(lambda: send(0.0))
    t0, log, prev = w.t, [], w.veh.velocity_ned[0]
    for _ in range(round(8.0 / DT)):
        s = w.t - t0
        send(s)
        w.step()
        log.append((s, (w.veh.velocity_ned[0] - prev) / DT))
        prev = w.veh.velocity_ned[0]
    late = [x for x in log if x[0] > 2.0]

    def misfit(d):
        return math.fsum((a - amp * math.sin(om * (s - d))) ** 2 for s, a in late)

    return min((k * 0.005 for k in range(80)), key=misfit)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=100.0, help="simulated s per scenario")
    args = ap.parse_args()

    scenarios = [
        "hold, paper disturbance",
        "hold, inner loop 100 Hz",
        "hold, sensor noise",
        "hold, wind 5 m/s + Dryden",
        "offboard velocity+accel",
        "offboard attitude",
    ]
    print(f"Physics 250 Hz RK4 + autopilot, {args.seconds:g} simulated s per scenario")
    print(f"{'scenario':28s} {'us/step':>8s} {'vehicle':>8s} {'autopil.':>8s} "
          f"{'sens+w':>8s} {'x realtime':>10s}")  # fmt: skip
    timings = {}
    for name in scenarios:
        r = time_scenario(name, args.seconds)
        timings[name] = r
        cells = [r["us_per_step"], r["us_vehicle"], r["us_autopilot"], r["us_sensors_wind"]]
        print(f"{name:28s} " + " ".join(f"{c:8.1f}" for c in cells) + f" {r['realtime_x']:10.0f}")

    figures = {}
    print()
    print(f"{'controller figure':44s} {'value':>10s}  bound")
    rows = []
    for axis, name in ((0, "roll"), (1, "pitch")):
        for hz in (250.0, 100.0):
            rise, over = attitude_step(axis, 10.0, hz)
            figures[f"{name}_10deg_{int(hz)}hz_rise_s"] = rise
            figures[f"{name}_10deg_{int(hz)}hz_overshoot_pct"] = over
            rows.append((f"{name} 10 deg step @{int(hz)} Hz: rise 10-90 % (s)", rise, "< 0.15"))
            rows.append((f"{name} 10 deg step @{int(hz)} Hz: overshoot (%)", over, "< 10"))
    rise, over = attitude_step(2, 30.0)
    figures.update(yaw_30deg_rise_s=rise, yaw_30deg_overshoot_pct=over)
    rows += [("yaw 30 deg step: rise 10-90 % (s)", rise, "< 0.7"),
             ("yaw 30 deg step: overshoot (%)", over, "< 15")]  # fmt: skip
    rise, over, settle = velocity_step()
    figures.update(vel_1ms_rise_s=rise, vel_1ms_overshoot_pct=over, vel_1ms_settle_5pct_s=settle)
    rows += [("velocity 1 m/s step: rise 10-90 % (s)", rise, "< 1.5"),
             ("velocity 1 m/s step: overshoot (%)", over, "< 20"),
             ("velocity 1 m/s step: within 5 % after (s)", settle, "< 6")]  # fmt: skip
    dev = hold_deviation()
    figures["hold_max_dev_m"] = dev
    rows.append(("hold 60 s, |w| <= 0.015 m/s^2: max dev. (m)", dev, "< 0.03"))
    lag = accel_ff_lag()
    figures["accel_ff_lag_s"] = lag
    rows.append(("acceleration feed-forward: lag (s)", lag, "<= 0.12"))
    for label, value, bound in rows:
        print(f"{label:44s} {value:10.3f}  {bound}")

    hold = timings["hold, paper disturbance"]
    result = {
        "us_per_step": round(hold["us_per_step"], 2),
        "us_vehicle_step": round(hold["us_vehicle"], 2),
        "us_autopilot_update": round(hold["us_autopilot"], 2),
        "ms_per_sim_second": round(hold["us_per_step"] * 250 / 1000, 2),
        "realtime_factor": round(hold["realtime_x"], 1),
        "worst_us_per_step": round(max(r["us_per_step"] for r in timings.values()), 2),
        "us_per_step_wind": round(timings["hold, wind 5 m/s + Dryden"]["us_per_step"], 2),
        **{k: round(v, 4) for k, v in figures.items()},
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
