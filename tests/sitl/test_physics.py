"""The SITL's rigid-body quadrotor, disturbances and sensor noise (sitl/vehicle)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import statistics

import pytest

from sitl.config import DisturbanceConfig, SensorNoiseConfig, VehicleConfig
from sitl.vehicle import G, Quadrotor, Sensors, make_disturbance

DT = 1.0 / 250.0
NO_DRAG = dataclasses.replace(
    VehicleConfig(), linear_drag_n_s_m=(0.0, 0.0, 0.0), drag_cd_area_m2=(0.0, 0.0, 0.0)
)
ZERO = (0.0, 0.0, 0.0)


def fly(veh: Quadrotor, seconds: float, cmd, dt: float = DT, accel=ZERO) -> None:
    """Step ``veh`` for ``seconds`` with a constant or time-dependent motor command."""
    n = round(seconds / dt)
    for k in range(n):
        c = cmd(k * dt) if callable(cmd) else cmd
        veh.step(dt, c, accel)


def yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rotate(q, v):
    """R(q) v for q body -> NED."""
    w, x, y, z = q
    r = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return tuple(sum(r[i][j] * v[j] for j in range(3)) for i in range(3))


# ---------------------------------------------------------------- hover, free fall, ground


@pytest.mark.parametrize("mass", [1.2, 2.0])
def test_hover_at_hover_throttle_holds_altitude_to_1cm_over_10s(mass: float) -> None:
    cfg = dataclasses.replace(VehicleConfig(), mass_kg=mass)
    veh = Quadrotor(cfg, (1.0, -2.0, -3.0), 0.7, hovering=True)
    assert veh.hover_throttle == pytest.approx(mass * G / (4 * cfg.rotor_thrust_max_n))
    h = veh.hover_throttle
    worst = 0.0
    for _ in range(10 * 250):
        veh.step(DT, (h, h, h, h), ZERO)
        p = veh.position_ned
        worst = max(worst, abs(p[2] + 3.0), math.hypot(p[0] - 1.0, p[1] + 2.0))
    assert worst < 0.01
    assert not veh.on_ground
    # an accelerometer in hover reads -g along body z
    assert veh.specific_force_frd == pytest.approx((0.0, 0.0, -G), abs=1e-6)


def test_hover_throttle_from_rest_climbs_off_and_lower_thrust_descends() -> None:
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -5.0), 0.0, hovering=True)
    h = veh.hover_throttle
    fly(veh, 1.0, (1.1 * h,) * 4)
    assert veh.velocity_ned[2] < -0.5  # climbs (NED z up is negative)
    veh.reset((0.0, 0.0, -5.0), 0.0, hovering=True)
    fly(veh, 1.0, (0.9 * h,) * 4)
    assert veh.velocity_ned[2] > 0.5


def test_free_fall_matches_g() -> None:
    veh = Quadrotor(NO_DRAG, (0.0, 0.0, -100.0), 0.3, hovering=False)
    fly(veh, 2.0, (0.0,) * 4)
    assert veh.velocity_ned == pytest.approx((0.0, 0.0, 2.0 * G), abs=1e-9)
    assert veh.position_ned[2] == pytest.approx(-100.0 + 0.5 * G * 4.0, abs=1e-9)
    # the accelerometer reads zero in free fall
    assert veh.specific_force_frd == pytest.approx(ZERO, abs=1e-12)


def test_linear_drag_gives_terminal_velocity() -> None:
    cfg = dataclasses.replace(NO_DRAG, linear_drag_n_s_m=(0.3, 0.3, 0.6))
    veh = Quadrotor(cfg, (0.0, 0.0, -1e4), 0.0, hovering=False)
    fly(veh, 40.0, (0.0,) * 4, dt=0.01)
    assert veh.velocity_ned[2] == pytest.approx(cfg.mass_kg * G / 0.6, rel=1e-3)


def test_resting_on_the_ground_stays_there() -> None:
    veh = Quadrotor(VehicleConfig(), (2.0, 3.0, 0.0), 1.0, hovering=False)
    assert veh.on_ground
    fly(veh, 2.0, (0.3,) * 4)  # below hover throttle: cannot lift
    assert veh.on_ground
    assert veh.position_ned == (2.0, 3.0, 0.0)
    assert veh.velocity_ned == ZERO
    assert yaw_of(veh.quaternion) == pytest.approx(1.0)
    assert veh.specific_force_frd == (0.0, 0.0, -G)


def test_dropped_vehicle_never_falls_through_the_ground() -> None:
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -2.0), 0.0, hovering=False)
    deepest = -math.inf
    for _ in range(3 * 250):
        veh.step(DT, (0.0,) * 4, ZERO)
        deepest = max(deepest, veh.position_ned[2])
    assert deepest <= 0.0
    assert veh.on_ground
    assert veh.velocity_ned == ZERO
    assert veh.rates_frd == ZERO


def test_full_thrust_lifts_off_the_ground() -> None:
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, 0.0), 0.0, hovering=False)
    fly(veh, 1.0, (1.0,) * 4)
    assert not veh.on_ground
    assert veh.position_ned[2] < -1.0


def test_landing_with_tilt_settles_level_keeping_heading() -> None:
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -0.5), 0.0, hovering=False)
    half = 0.5 * 0.2  # 0.2 rad roll, 0.4 rad yaw
    q = (math.cos(half) * math.cos(0.2), math.sin(half) * math.cos(0.2), 0.0, math.sin(0.2))
    veh.set_state((0.0, 0.0, -0.5), (1.0, 0.0, 1.0), q, (0.0, 0.0, 0.0))
    fly(veh, 1.0, (0.0,) * 4)
    assert veh.on_ground
    assert veh.quaternion[1:3] == (0.0, 0.0)
    assert yaw_of(veh.quaternion) == pytest.approx(yaw_of(q), abs=1e-6)


# ---------------------------------------------------------------- rotors


def test_motor_lag_is_first_order_with_the_profile_time_constant() -> None:
    cfg = VehicleConfig()
    veh = Quadrotor(cfg, (0.0, 0.0, -50.0), 0.0, hovering=False)
    tau = cfg.motor_time_constant_s
    dt = tau / 10
    for _ in range(10):
        veh.step(dt, (0.8,) * 4, ZERO)
    expected = 0.8 * cfg.rotor_thrust_max_n * (1.0 - math.exp(-1.0))
    assert veh.rotor_thrust_n == pytest.approx((expected,) * 4, rel=1e-12)


def test_motor_commands_are_clamped_and_nan_is_zero() -> None:
    cfg = VehicleConfig()
    veh = Quadrotor(cfg, (0.0, 0.0, -50.0), 0.0, hovering=False)
    fly(veh, 1.0, (2.0, -1.0, float("nan"), 0.5))
    f = veh.rotor_thrust_n
    assert f[0] == pytest.approx(cfg.rotor_thrust_max_n)
    assert f[1] == pytest.approx(0.0, abs=1e-12)
    assert f[2] == pytest.approx(0.0, abs=1e-12)
    assert f[3] == pytest.approx(0.5 * cfg.rotor_thrust_max_n)


@pytest.mark.parametrize(
    ("delta", "axis"),
    [
        ((-1, 1, 1, -1), 0),  # left rotors (2, 3) harder: roll right (+)
        ((1, -1, 1, -1), 1),  # front rotors (1, 3) harder: pitch up (+)
        ((1, 1, -1, -1), 2),  # CCW rotors (1, 2) harder: yaw right (+)
    ],
)
def test_rotor_differentials_turn_the_body_the_frd_way(delta, axis) -> None:
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -10.0), 0.0, hovering=True)
    h = veh.hover_throttle
    fly(veh, 0.1, tuple(h + 0.05 * d for d in delta))
    rates = veh.rates_frd
    assert rates[axis] > 0.05
    for other in {0, 1, 2} - {axis}:
        assert abs(rates[other]) < 1e-3 * abs(rates[axis])


# ---------------------------------------------------------------- energy and kinematics


def test_torque_free_rotation_conserves_energy_and_angular_momentum() -> None:
    cfg = dataclasses.replace(NO_DRAG, inertia_kg_m2=(0.013, 0.02, 0.03))
    veh = Quadrotor(cfg, (0.0, 0.0, -1e5), 0.0, hovering=False)
    veh.set_state((0.0, 0.0, -1e5), ZERO, (1.0, 0.0, 0.0, 0.0), (1.0, 2.0, 0.5), (0.0,) * 4)
    inertia = cfg.inertia_kg_m2

    def invariants():
        w = veh.rates_frd
        energy = 0.5 * sum(i * o * o for i, o in zip(inertia, w, strict=True))
        h_ned = rotate(veh.quaternion, tuple(i * o for i, o in zip(inertia, w, strict=True)))
        return energy, h_ned

    e0, h0 = invariants()
    fly(veh, 10.0, (0.0,) * 4)
    e1, h1 = invariants()
    assert e1 == pytest.approx(e0, rel=1e-6)
    assert h1 == pytest.approx(h0, abs=1e-6 * math.dist(h0, ZERO))
    assert math.fsum(c * c for c in veh.quaternion) == pytest.approx(1.0, abs=1e-12)
    # the motion is not trivial: the body has tumbled
    assert abs(veh.rates_frd[0] - 1.0) > 0.1


def test_free_fall_conserves_mechanical_energy() -> None:
    veh = Quadrotor(NO_DRAG, (0.0, 0.0, -500.0), 0.0, hovering=False)
    veh.set_state((0.0, 0.0, -500.0), (3.0, -2.0, -8.0), (1.0, 0.0, 0.0, 0.0), ZERO, (0.0,) * 4)

    def energy():  # per unit mass; NED z is down so the potential is -g z
        return 0.5 * sum(v * v for v in veh.velocity_ned) - G * veh.position_ned[2]

    e0 = energy()
    fly(veh, 5.0, (0.0,) * 4)
    assert energy() == pytest.approx(e0, rel=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_constant_body_rate_integrates_to_the_exact_rotation(axis: int) -> None:
    veh = Quadrotor(NO_DRAG, (0.0, 0.0, -1e5), 0.0, hovering=False)
    rate = [0.0, 0.0, 0.0]
    rate[axis] = 0.5
    veh.set_state((0.0, 0.0, -1e5), ZERO, (1.0, 0.0, 0.0, 0.0), tuple(rate), (0.0,) * 4)
    fly(veh, 2.0, (0.0,) * 4)
    expected = [math.cos(0.5), 0.0, 0.0, 0.0]
    expected[1 + axis] = math.sin(0.5)  # angle 1 rad about the axis
    assert veh.quaternion == pytest.approx(tuple(expected), abs=1e-9)


def test_tilted_thrust_accelerates_along_the_tilt() -> None:
    # pitch nose-down (negative pitch in FRD) at hover thrust: accelerates north
    veh = Quadrotor(NO_DRAG, (0.0, 0.0, -50.0), 0.0, hovering=True)
    th = -0.1
    q = (math.cos(th / 2), 0.0, math.sin(th / 2), 0.0)
    veh.set_state((0.0, 0.0, -50.0), ZERO, q, ZERO)
    h = veh.hover_throttle
    veh.step(DT, (h,) * 4, ZERO)
    ax = veh.velocity_ned[0] / DT
    assert ax == pytest.approx(G * math.tan(-th) * math.cos(th) ** 2, rel=0.02)


def test_rk4_converges_at_fourth_order() -> None:
    def command(t: float):
        # a busy manoeuvre, piecewise constant on a 20 ms grid shared by every step size
        k = int(t / 0.02 + 1e-9)
        s = math.sin(0.7 * k)
        return (0.55 + 0.2 * s, 0.5 - 0.15 * s, 0.52 + 0.1 * math.cos(k), 0.48)

    def final(dt: float):
        veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -20.0), 0.0, hovering=True)
        fly(veh, 1.0, command, dt=dt)
        return veh.position_ned + veh.velocity_ned + veh.quaternion + veh.rates_frd

    ref = final(0.02 / 64)
    errors = [math.dist(final(dt), ref) for dt in (0.004, 0.002, 0.001)]
    assert errors[0] < 1e-4
    for coarse, fine in itertools.pairwise(errors):
        assert coarse / fine > 12.0  # 16 for exact fourth order


# ---------------------------------------------------------------- disturbances


def test_no_disturbance_is_zero() -> None:
    d = make_disturbance(DisturbanceConfig(type="none"))
    assert d.accel_ned(0.0) == ZERO and d.accel_ned(123.4) == ZERO


def test_constant_wind_pushes_the_vehicle_as_half_a_t_squared() -> None:
    d = make_disturbance(DisturbanceConfig(type="constant", constant_m_s2=(0.2, -0.1, 0.0)))
    veh = Quadrotor(NO_DRAG, (0.0, 0.0, -10.0), 0.0, hovering=True)
    h = veh.hover_throttle
    for k in range(500):
        veh.step(DT, (h,) * 4, d.accel_ned(k * DT))
    assert veh.position_ned[0] == pytest.approx(0.5 * 0.2 * 4.0, rel=1e-9)
    assert veh.position_ned[1] == pytest.approx(-0.5 * 0.1 * 4.0, rel=1e-9)


@pytest.mark.parametrize("process", ["piecewise_constant", "gauss_markov"])
def test_bounded_random_stays_in_the_ball_and_is_seeded(process: str) -> None:
    cfg = DisturbanceConfig(type="bounded_random", w_bar=0.015, process=process, seed=7)
    a, b = make_disturbance(cfg), make_disturbance(cfg)
    other = make_disturbance(dataclasses.replace(cfg, seed=8))
    ts = [k * 0.004 for k in range(20000)]
    wa = [a.accel_ned(t) for t in ts]
    assert max(math.dist(w, ZERO) for w in wa) <= 0.015 + 1e-15
    assert wa == [b.accel_ned(t) for t in ts]
    assert wa != [other.accel_ned(t) for t in ts]
    distinct = {w for w in wa}
    assert len(distinct) > 50  # it varies
    # it uses the ball, not a shell or a corner
    assert statistics.fmean(math.dist(w, ZERO) for w in wa) > 0.005


def test_bounded_random_does_not_depend_on_the_query_rate() -> None:
    cfg = DisturbanceConfig(type="bounded_random", process="gauss_markov", seed=3)
    fast, slow = make_disturbance(cfg), make_disturbance(cfg)
    for k in range(4000):
        fast.accel_ned(k * 0.001)
    assert fast.accel_ned(3.5) == slow.accel_ned(3.5)


def test_piecewise_constant_holds_for_hold_s() -> None:
    cfg = DisturbanceConfig(type="bounded_random", hold_s=0.5, seed=1)
    d = make_disturbance(cfg)
    assert d.accel_ned(0.01) == d.accel_ned(0.49)
    assert d.accel_ned(0.49) != d.accel_ned(0.51)


def test_gust_is_sinusoidal_and_a_gust_event_is_windowed() -> None:
    cfg = DisturbanceConfig(type="gust", gust_amplitude_m_s2=(0.5, 0.0, -0.2), gust_period_s=4.0)
    d = make_disturbance(cfg)
    assert d.accel_ned(1.0) == pytest.approx((0.5, 0.0, -0.2))
    assert d.accel_ned(3.0) == pytest.approx((-0.5, 0.0, 0.2))
    ev = make_disturbance(dataclasses.replace(cfg, gust_start_s=10.0, gust_duration_s=2.0))
    assert ev.accel_ned(9.9) == ZERO and ev.accel_ned(12.1) == ZERO
    assert ev.accel_ned(11.0) == pytest.approx((0.5, 0.0, -0.2))


# ---------------------------------------------------------------- sensors


def test_noise_free_sensors_report_the_truth() -> None:
    veh = Quadrotor(VehicleConfig(), (1.0, 2.0, -3.0), 0.5, hovering=True)
    est = Sensors(SensorNoiseConfig()).measure(veh)
    assert est.q == veh.quaternion
    assert est.position_ned == veh.position_ned
    assert est.velocity_ned == veh.velocity_ned
    assert est.rates_frd == veh.rates_frd
    assert est.specific_force_frd == veh.specific_force_frd


def test_sensor_noise_has_the_profile_deviation_and_is_seeded() -> None:
    cfg = SensorNoiseConfig(attitude_rad=0.01, rate_rad_s=0.02, velocity_m_s=0.05, seed=4)
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -3.0), 0.0, hovering=True)
    s1, s2 = Sensors(cfg), Sensors(cfg)
    e1 = [s1.measure(veh) for _ in range(3000)]
    e2 = [s2.measure(veh) for _ in range(3000)]
    assert e1 == e2
    vel = [e.velocity_ned[0] for e in e1]
    rate = [e.rates_frd[1] for e in e1]
    roll = [2.0 * e.q[1] for e in e1]  # small angle: q_x = roll / 2
    assert statistics.pstdev(vel) == pytest.approx(0.05, rel=0.1)
    assert statistics.pstdev(rate) == pytest.approx(0.02, rel=0.1)
    assert statistics.pstdev(roll) == pytest.approx(0.01, rel=0.1)
    assert all(math.fsum(c * c for c in e.q) == pytest.approx(1.0) for e in e1)
    assert [e.position_ned for e in e1[:3]] == [veh.position_ned] * 3  # position noise is 0
