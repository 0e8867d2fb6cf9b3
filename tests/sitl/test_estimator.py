"""The SITL's estimator model (sitl/vehicle/estimator.py): each error's statistics, presets,
the streams built from the estimate, and ``enabled: false`` as the old truth plus white noise.

Statistics come from many seeds at once (independent realisations), with a coarse step where
the model allows it, so they are tight and quick.
"""

from __future__ import annotations

import dataclasses
import math
import random
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import PROFILE, free_instance

from sitl.autopilot.quat import euler_of, from_euler
from sitl.config import (
    ESTIMATOR_PRESETS,
    EstimatorConfig,
    EstimatorErrors,
    SensorNoiseConfig,
    VehicleConfig,
    load_sitl_config,
)
from sitl.mavlink.telemetry import (
    HomePosition,
    build_attitude,
    build_attitude_quaternion,
    build_global_position_int,
    build_gps_raw_int,
    build_highres_imu,
    build_local_position_ned,
    build_odometry,
    rotate_to_body,
)
from sitl.schema import ProfileError
from sitl.sim import RunOptions, Simulation
from sitl.truthlog import COLUMNS, read_truth_log
from sitl.vehicle import Estimator, GaussMarkov, Quadrotor, Sensors

ROOT = Path(__file__).resolve().parents[2]
NO_NOISE = SensorNoiseConfig()
ZERO = (0.0, 0.0, 0.0)


def only(**errors: float) -> EstimatorErrors:
    """No error but these (the dataclass defaults keep their time constants)."""
    return dataclasses.replace(EstimatorErrors(), **errors)


def hovering(yaw: float = 0.0) -> Quadrotor:
    return Quadrotor(VehicleConfig(), (1.0, 2.0, -3.0), yaw, hovering=True)


def estimator(errors: EstimatorErrors | None, seed: int = 0, dt: float = 0.004) -> Estimator:
    return Estimator(Sensors(NO_NOISE), errors, seed, dt)


def corr(a: list[float], b: list[float]) -> float:
    return statistics.correlation(a, b)


def wrap(a: float) -> float:
    return math.remainder(a, math.tau)


# ---------------------------------------------------------------- Gauss-Markov


@pytest.mark.parametrize(("order", "rho_at_tau"), [(1, math.exp(-1.0)), (2, 2.0 * math.exp(-1.0))])
def test_gauss_markov_has_its_sigma_and_time_constant(order: int, rho_at_tau: float) -> None:
    sigma, tau, dt = 0.2, 10.0, 0.1
    starts, later, ends = [], [], []
    for seed in range(1500):
        g = GaussMarkov(sigma, tau, dt, random.Random(seed), order)
        rng = random.Random(10_000 + seed)
        starts.append(g.value)
        for _ in range(round(tau / dt)):
            g.step(rng.gauss(0.0, 1.0))
        later.append(g.value)
        for _ in range(round(2 * tau / dt)):
            g.step(rng.gauss(0.0, 1.0))
        ends.append(g.value)
    # stationary from the start, and still so 3 tau later
    assert statistics.pstdev(starts) == pytest.approx(sigma, rel=0.06)
    assert statistics.pstdev(ends) == pytest.approx(sigma, rel=0.06)
    assert abs(statistics.fmean(starts)) < 0.02
    # autocorrelation at one tau: exp(-1) (order 1), 2 exp(-1) (order 2)
    assert corr(starts, later) == pytest.approx(rho_at_tau, abs=0.05)


def test_second_order_gauss_markov_is_smooth_where_first_order_is_a_random_walk() -> None:
    def roughness(order: int) -> float:
        g = GaussMarkov(0.15, 20.0, 0.004, random.Random(1), order)
        rng = random.Random(2)
        steps = []
        prev = g.value
        for _ in range(5000):
            g.step(rng.gauss(0.0, 1.0))
            steps.append(abs(g.value - prev))
            prev = g.value
        return max(steps)

    # per 4 ms step: 0.15 sqrt(2 dt / tau) ~ 3 mm of a random walk, microns when smooth
    assert roughness(1) > 5e-3
    assert roughness(2) < 1e-4


# ---------------------------------------------------------------- each error


def test_position_wander_is_horizontal_gauss_markov_with_the_preset_statistics() -> None:
    e = only(position_sigma_m=0.15, position_tau_s=30.0)
    veh = hovering()
    starts, later, down = [], [], []
    for seed in range(600):
        est = estimator(e, seed, dt=0.25)
        p0 = est.update(0.0, veh).position_ned
        for k in range(1, 121):  # 30 s = tau
            p = est.update(0.25 * k, veh).position_ned
        starts.append(p0[0] - veh.position_ned[0])
        later.append(p[0] - veh.position_ned[0])
        down.append(p[2] - veh.position_ned[2])
    assert statistics.pstdev(starts) == pytest.approx(0.15, rel=0.1)
    assert statistics.pstdev(later) == pytest.approx(0.15, rel=0.1)
    assert corr(starts, later) == pytest.approx(math.exp(-1.0), abs=0.08)
    assert max(map(abs, down)) == 0.0  # the altitude error is the baro's alone


def test_velocity_bias_statistics_and_it_is_not_integrated_into_the_position() -> None:
    e = only(velocity_bias_sigma_m_s=0.15, velocity_bias_vertical_sigma_m_s=0.05)
    veh = hovering()
    north, down = [], []
    for seed in range(800):
        est = estimator(e, seed, dt=0.5)
        for k in range(20):
            out = est.update(0.5 * k, veh)
        north.append(out.velocity_ned[0])
        down.append(out.velocity_ned[2])
        # EKF2-like: the position does not follow the velocity error
        assert out.position_ned == veh.position_ned
    assert statistics.pstdev(north) == pytest.approx(0.15, rel=0.1)
    assert statistics.pstdev(down) == pytest.approx(0.05, rel=0.1)
    assert abs(statistics.fmean(north)) < 0.015


def test_an_acceleration_leaves_a_velocity_transient_that_decays() -> None:
    # px4_sih's transient: 2 m/s^2 for 1 s leaves 0.3-0.4 m/s, gone a few tau after.
    p = ESTIMATOR_PRESETS["px4_sih"]
    e = only(
        velocity_transient_gain=p.velocity_transient_gain,
        velocity_transient_tau_s=p.velocity_transient_tau_s,
    )
    veh = hovering()
    est = estimator(e)
    dt, t, v = 0.004, 0.0, 0.0
    err = []
    for k in range(1250):  # 1 s at 2 m/s^2 north, then 4 s at constant speed
        t = k * dt
        v = 2.0 * min(t, 1.0)
        veh.set_state(veh.position_ned, (v, 0.0, 0.0), veh.quaternion, ZERO)
        out = est.update(t, veh)
        err.append(out.velocity_ned[0] - v)
    peak = max(err, key=abs)
    assert 0.3 <= peak <= 0.4, peak
    assert peak == pytest.approx(err[249], abs=1e-3)  # the largest at the end of the push
    assert abs(err[-1]) < 0.03 * abs(peak) + 1e-3  # 4 tau later: e^-4 of it
    assert err[1000] == pytest.approx(err[249] * math.exp(-3.0), rel=0.05)


def _yaw_manoeuvre(est: Estimator, veh: Quadrotor, angle: float, rate: float, t0: float) -> float:
    """Turn the truth's yaw by ``angle`` (rad) at ``rate`` (rad/s); the time it ends."""
    dt = est._dt
    n = round(abs(angle) / rate / dt)
    yaw0 = euler_of(veh.quaternion)[2]
    for k in range(1, n + 1):
        yaw = yaw0 + math.copysign(rate, angle) * k * dt
        veh.set_state(veh.position_ned, ZERO, from_euler(0.0, 0.0, yaw), (0.0, 0.0, rate))
        est.update(t0 + k * dt, veh)
    return t0 + n * dt


def _heading_error(est: Estimator, veh: Quadrotor, t: float) -> float:
    out = est.update(t, veh)
    return wrap(euler_of(out.q)[2] - euler_of(veh.quaternion)[2])


def test_heading_error_grows_with_the_yaw_manoeuvre_and_decays_slowly() -> None:
    p = ESTIMATOR_PRESETS["px4_sih"]
    e = only(heading_gain=p.heading_gain, heading_tau_s=p.heading_tau_s)
    veh = hovering()
    est = estimator(e, seed=4, dt=0.02)
    assert _heading_error(est, veh, 0.0) == 0.0
    t = _yaw_manoeuvre(est, veh, math.pi / 2, 0.5, 0.0)
    quarter = _heading_error(est, veh, t)
    # 0.05 rad per rad yawed, less the little that decayed over the 3.1 s turn
    assert abs(quarter) == pytest.approx(0.05 * math.pi / 2 * math.exp(-1.6 / 30.0), rel=0.03)
    t = _yaw_manoeuvre(est, veh, math.pi, 0.5, t)  # a half turn more, its own random sign
    after = _heading_error(est, veh, t)
    added = after - quarter * math.exp(-2.0 * math.pi / 30.0)
    assert abs(added) == pytest.approx(0.05 * math.pi * math.exp(-math.pi / 30.0), rel=0.03)
    # hovering, magnetometer fusion takes it back with tau = 30 s
    for k in range(1, 1501):
        out = _heading_error(est, veh, t + 0.02 * k)
    assert out == pytest.approx(after * math.exp(-1.0), rel=0.03)


def test_each_yaw_manoeuvre_draws_its_own_sign() -> None:
    e = only(heading_gain=0.05)
    signs = []
    for seed in range(40):
        veh = hovering()
        est = estimator(e, seed, dt=0.02)
        t = _yaw_manoeuvre(est, veh, 1.0, 0.5, 0.0)
        signs.append(math.copysign(1.0, _heading_error(est, veh, t)))
    assert 10 <= signs.count(1.0) <= 30  # a fair coin (the direction yawed is the same)


def test_tilt_errors_are_roll_and_pitch_at_any_heading() -> None:
    e = only(tilt_sigma_rad=0.01)
    rolls, pitches = [], []
    for seed in range(800):
        veh = hovering(yaw=1.2)
        out = estimator(e, seed, dt=0.5).update(0.0, veh)
        r, p, y = euler_of(out.q)
        rolls.append(r)
        pitches.append(p)
        assert y == pytest.approx(1.2, abs=1e-3)  # tilt leaves the heading (to second order)
    assert statistics.pstdev(rolls) == pytest.approx(0.01, rel=0.1)
    assert statistics.pstdev(pitches) == pytest.approx(0.01, rel=0.1)
    assert abs(corr(rolls, pitches)) < 0.1
    assert max(map(abs, rolls + pitches)) < 0.045


def test_baro_offset_starts_high_and_settles() -> None:
    p = ESTIMATOR_PRESETS["px4_sih"]
    est = estimator(only(baro_offset_m=p.baro_offset_m, baro_tau_s=p.baro_tau_s), dt=0.1)
    veh = hovering()
    above = {}
    for k in range(1501):
        out = est.update(0.1 * k, veh)
        if k % 50 == 0:
            above[k // 10] = veh.position_ned[2] - out.position_ned[2]  # estimate above truth
    b0 = p.baro_offset_m
    assert b0 > 0.1 and above[0] == pytest.approx(b0)
    assert all(above[s] <= above[s - 5] for s in range(5, 151, 5))  # settles, never overshoots
    assert above[35] == pytest.approx(b0 * math.exp(-1.0))
    assert above[150] < 0.02


def test_the_estimate_is_seeded() -> None:
    def run(seed: int) -> list[Any]:
        veh = hovering()
        est = estimator(ESTIMATOR_PRESETS["px4_sih"], seed)
        return [est.update(k * 0.004, veh) for k in range(500)]

    assert run(5) == run(5)
    assert run(5) != run(6)


# ---------------------------------------------------------------- presets and profile


def test_presets_build_from_the_profile_and_keys_override_them(tmp_path: Path) -> None:
    cfg = load_sitl_config(ROOT / "config" / "sitl.yaml").estimator
    assert cfg.enabled and cfg.preset == "auto"
    assert cfg.errors("px4") == ESTIMATOR_PRESETS["px4_sih"]
    assert cfg.errors("ardupilot") == ESTIMATOR_PRESETS["ardupilot"]
    px4, ap = ESTIMATOR_PRESETS["px4_sih"], ESTIMATOR_PRESETS["ardupilot"]
    # the measured magnitudes: PX4's errors several times ArduCopter's
    assert px4.heading_gain > 5 * ap.heading_gain and px4.baro_offset_m > 4 * ap.baro_offset_m
    assert px4.velocity_bias_sigma_m_s > 5 * ap.velocity_bias_sigma_m_s

    def load(section: dict[str, Any]) -> EstimatorConfig:
        path = tmp_path / "p.yaml"
        path.write_text(yaml.safe_dump({"sitl": {"estimator": section}}))
        return load_sitl_config(path).estimator

    over = load({"preset": "px4_sih", "heading_gain": 0.1, "baro_offset_m": 0.0})
    assert over.errors("ardupilot") == dataclasses.replace(px4, heading_gain=0.1, baro_offset_m=0.0)
    assert load({"preset": "custom", "tilt_sigma_rad": 0.02}).errors() == only(tilt_sigma_rad=0.02)
    with pytest.raises(ProfileError, match=r"sitl\.estimator\.preset"):
        load({"preset": "px4"})
    with pytest.raises(ProfileError, match=r"sitl\.estimator\.tilt_sigma_rad"):
        load({"tilt_sigma_rad": -0.01})
    with pytest.raises(ProfileError, match=r"sitl\.estimator\.heading_sigma"):
        load({"heading_sigma": 0.01})


def test_every_error_is_a_key_of_the_profile_section() -> None:
    errors = {f.name for f in dataclasses.fields(EstimatorErrors)}
    section = {f.name for f in dataclasses.fields(EstimatorConfig)}
    assert errors <= section
    assert section - errors == {"enabled", "preset", "seed"}


def test_disabled_is_the_old_truth_plus_white_noise() -> None:
    noise = SensorNoiseConfig(attitude_rad=0.01, rate_rad_s=0.02, velocity_m_s=0.05, seed=4)
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -3.0), 0.3, hovering=True)
    old = Sensors(noise)
    est = Estimator(Sensors(noise), None, 3, 0.004)
    h = veh.hover_throttle
    for k in range(800):
        veh.step(0.004, (h * 1.01, h, h * 0.99, h), (0.1, 0.0, 0.0))
        assert est.update(k * 0.004, veh) == old.measure(veh)


# ---------------------------------------------------------------- the streams


@dataclass
class World:
    """What the telemetry builders read (sitl.mavlink.telemetry.WorldView)."""

    t: float
    vehicle: Quadrotor
    estimate: Any
    autopilot: Any
    home: HomePosition


def test_every_stream_reports_the_one_estimate_not_the_truth() -> None:
    veh = Quadrotor(VehicleConfig(), (1.0, 2.0, -3.0), 0.4, hovering=True)
    veh.set_state(veh.position_ned, (0.5, -0.2, 0.1), from_euler(0.05, -0.03, 0.4), (0, 0, 0.1))
    big = only(
        position_sigma_m=0.3,
        velocity_bias_sigma_m_s=0.3,
        velocity_bias_vertical_sigma_m_s=0.1,
        tilt_sigma_rad=0.03,
        baro_offset_m=0.8,
    )
    est = estimator(big, seed=2)
    est.update(0.0, veh)
    est.heading = 0.1  # as if after a manoeuvre
    for k in range(1, 6):  # to the next update of the slow errors
        e = est.update(0.004 * k, veh)
    assert min(abs(a - b) for a, b in zip(e.position_ned, veh.position_ned, strict=True)) > 1e-3
    roll, pitch, yaw = euler_of(e.q)
    assert wrap(yaw - 0.4) == pytest.approx(0.1, abs=0.01)
    mav = mavlink.MAVLink(None)
    home = HomePosition(47.0, 8.0, 400.0)
    w = World(0.02, veh, e, None, home)

    att = build_attitude(mav, w)
    assert (att.roll, att.pitch, att.yaw) == pytest.approx((roll, pitch, yaw), abs=1e-6)
    aq = build_attitude_quaternion(mav, w)
    assert (aq.q1, aq.q2, aq.q3, aq.q4) == pytest.approx(e.q, abs=1e-6)
    lpn = build_local_position_ned(mav, w)
    assert (lpn.x, lpn.y, lpn.z, lpn.vx, lpn.vy, lpn.vz) == pytest.approx(
        (*e.position_ned, *e.velocity_ned), abs=1e-6
    )
    odo = build_odometry(mav, w)
    assert list(odo.q) == pytest.approx(list(e.q), abs=1e-6)
    assert (odo.x, odo.y, odo.z) == pytest.approx(e.position_ned, abs=1e-6)
    # body velocity is the estimate's, rotated by the estimate's attitude
    assert (odo.vx, odo.vy, odo.vz) == pytest.approx(rotate_to_body(e.q, e.velocity_ned), abs=1e-6)
    gpi = build_global_position_int(mav, w)
    assert gpi.relative_alt == int(-e.position_ned[2] * 1000)
    assert gpi.hdg == int(math.degrees(yaw) % 360.0 * 100)
    assert (gpi.vx, gpi.vy) == (int(e.velocity_ned[0] * 100), int(e.velocity_ned[1] * 100))
    imu = build_highres_imu(mav, w)
    assert imu.pressure_alt == pytest.approx(home.alt_m - e.position_ned[2], abs=1e-4)
    gps = build_gps_raw_int(mav, w)
    assert gps.alt == int((home.alt_m - e.position_ned[2]) * 1000)


# ---------------------------------------------------------------- closed loop, in-process


def _simulation(scenario: str, enabled: bool, seed: int, **opts: Any) -> Simulation:
    """The real Simulation from the profile (its UDP links on free ports), no camera."""
    base = load_sitl_config(PROFILE)
    cfg = dataclasses.replace(
        base, estimator=dataclasses.replace(base.estimator, enabled=enabled, seed=seed)
    )
    run = RunOptions(
        scenario=scenario, speed=math.inf, instance=free_instance(), camera=False, **opts
    )
    return Simulation(cfg, run)


def _hold_zero_velocity(enabled: bool, seed: int) -> dict[str, float]:
    """Hovering at the desired pose, then OFFBOARD zero velocity for 5 s."""
    sim = _simulation("desired", enabled, seed)
    ap = sim.autopilot
    try:
        for _ in range(250):  # 1 s in hold first
            sim.step()

        def setpoint() -> None:
            nan = math.nan
            ap.setpoint_local_ned(sim.t, 1, MASK_VELOCITY, (nan,) * 3, ZERO, (nan,) * 3, 0.0, nan)

        setpoint()
        assert ap.command_set_mode(sim.t, 6, 0) == 0  # OFFBOARD
        p0 = sim.vehicle.position_ned
        drift_of_bias = [0.0, 0.0]  # what the truth should travel: minus the velocity error
        v_est = []
        for k in range(5 * 250):
            if k % 12 == 0:
                setpoint()  # ~20 Hz
            sim.step()
            e, v = sim.estimate, sim.vehicle
            for i in range(2):
                drift_of_bias[i] -= (e.velocity_ned[i] - v.velocity_ned[i]) * sim.dt
            if k >= 250:
                v_est.append(math.hypot(e.velocity_ned[0], e.velocity_ned[1]))
        p1 = sim.vehicle.position_ned
        assert ap.mode.name == "OFFBOARD"
    finally:
        sim.close()
    return {
        "truth_moved_m": math.hypot(p1[0] - p0[0], p1[1] - p0[1]),
        "bias_drift_m": math.hypot(*drift_of_bias),
        "mismatch_m": math.hypot(
            p1[0] - p0[0] - drift_of_bias[0], p1[1] - p0[1] - drift_of_bias[1]
        ),
        "est_speed_mean_m_s": statistics.fmean(v_est),
    }


MASK_VELOCITY = 0b0000_1101_1100_0111  # velocity + yaw


@pytest.mark.integration
def test_holding_zero_velocity_the_truth_drifts_while_the_estimate_stays_still() -> None:
    # As PX4 did in OFFBOARD: about 1 m in 5 s on the truth, the estimate held still.
    on = _hold_zero_velocity(True, seed=6)  # a bias of 0.17 m/s, about the median
    assert on["est_speed_mean_m_s"] < 0.05
    assert 0.5 < on["truth_moved_m"] < 2.0
    # the truth travels at minus the velocity error, but for the little the velocity loop
    # lets the estimate move while the bias wanders (0.01-0.04 m/s)
    assert on["mismatch_m"] < 0.25 * on["bias_drift_m"]
    off = _hold_zero_velocity(False, seed=6)
    assert off["truth_moved_m"] < 0.02 and off["est_speed_mean_m_s"] < 0.01


@pytest.mark.integration
def test_an_airborne_start_holds_where_it_believes_and_the_truth_log_keeps_the_truth(
    tmp_path: Path,
) -> None:
    log = tmp_path / "truth.csv"
    sim = _simulation("paper", True, 3, truth_log=log, duration_s=2.0)
    try:
        sim.run()
    finally:
        sim.close()
    cols = read_truth_log(log)
    header = list(cols)
    assert header == list(COLUMNS)
    est = ["est_dx", "est_dy", "est_dz", "est_dvx", "est_dvy", "est_dvz"]
    # appended after the older columns (the wind's come after them)
    assert header[27:36] == [*est, "est_droll", "est_dpitch", "est_dyaw"]
    assert header.index("frame_number") == 26  # the older columns where they were
    # The truth at the scenario's pose (it does not descend by the baro's offset) ...
    assert cols["z"][0] == pytest.approx(-3.0) and max(abs(z + 3.0) for z in cols["z"]) < 0.1
    xy = zip(cols["x"], cols["y"], strict=True)
    assert max(math.hypot(x + 1.0, y + 0.6) for x, y in xy) < 0.1
    # ... and the estimate the offset above it, and off in the horizontal
    baro = ESTIMATOR_PRESETS["px4_sih"].baro_offset_m
    assert cols["est_dz"][0] == pytest.approx(-baro, abs=1e-3)
    assert abs(cols["est_dx"][0]) + abs(cols["est_dy"][0]) > 0.01
    assert sim.autopilot.home_ned[2] == pytest.approx(-baro, abs=1e-3)  # the ground, believed


@pytest.mark.integration
def test_it_lands_and_disarms_standing_on_a_velocity_bias() -> None:
    # Seed 11 stands on the ground reading 0.33 m/s: PX4's land detector (LNDMC_XY_VEL_MAX
    # 1.5 m/s) lands; a 0.25 m/s bound on the speed never did (this seed of 16).
    sim = _simulation("ground", True, 11)
    ap = sim.autopilot
    try:
        for _ in range(250):
            sim.step()
        assert ap.command_arm(sim.t, True, False) == 0
        assert ap.command_takeoff(sim.t, math.nan, 0.0) == 0
        for _ in range(8 * 250):
            sim.step()
        assert ap.landed_state == 2 and sim.vehicle.position_ned[2] < -2.0
        assert ap.command_land(sim.t) == 0
        for _ in range(12 * 250):
            sim.step()
        assert sim.vehicle.on_ground
        assert math.hypot(*sim.estimate.velocity_ned[:2]) > 0.25
        assert not ap.armed and ap.landed_state == 1
    finally:
        sim.close()
