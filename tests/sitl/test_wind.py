"""Wind as air velocity (sitl/vehicle/wind.py) and the drag it acts through (quadrotor.py).

- Dryden turbulence: per-axis standard deviation within 10 % of sigma over a long seeded run,
  autocorrelation at the lag L / V as Dryden's (e^-1 for u, e^-1 / 2 for v and w), the
  same realisation whatever rate it is asked at.
- The 1-cosine gust's shape, by duration and by length.
- Drag on v - wind: sign and size; a hovering vehicle drifts downwind uncontrolled, and the
  autopilot's position hold holds it, tilted into the wind by atan(drag / g).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl.autopilot import Autopilot
from sitl.autopilot.params import default_values
from sitl.autopilot.quat import euler_of
from sitl.config import (
    TURBULENCE_SIGMA_M_S,
    AutopilotConfig,
    SensorNoiseConfig,
    VehicleConfig,
    WindConfig,
)
from sitl.schema import ProfileError
from sitl.vehicle import G, Quadrotor, Sensors
from sitl.vehicle.wind import GRID_S, NoWind, _p_tail, make_wind

ZERO = (0.0, 0.0, 0.0)
DT = 1.0 / 250.0


def series(cfg: WindConfig, seconds: float, step: float = GRID_S, velocity=ZERO) -> np.ndarray:
    w = make_wind(cfg)
    return np.array([w.update(k * step, ZERO, velocity) for k in range(round(seconds / step))])


def autocorr(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


# ---------------------------------------------------------------- Dryden turbulence


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dryden_has_the_sigmas_and_the_correlation_lengths(seed: int) -> None:
    # 80 m/s: L_u / V = 2.5 s, so 2000 s hold 800 correlation times (sampling error of the
    # std about 3 %, of a correlation about 0.03; a time scale off by 2 moves one by > 0.18)
    v = 80.0
    cfg = WindConfig(turbulence="light", airspeed_m_s=v, seed=seed)
    x = series(cfg, 2000.0)
    sigma = TURBULENCE_SIGMA_M_S["light"]
    assert x.std(axis=0) == pytest.approx(sigma, rel=0.10)
    assert np.abs(x.mean(axis=0)).max() < 0.25
    lu, lv, lw = cfg.turbulence_length_m
    # u: e^-xi at xi = V tau / L; v and w: (1 - xi / 2) e^-xi
    assert autocorr(x[:, 0], round(lu / v / GRID_S)) == pytest.approx(math.exp(-1), abs=0.1)
    assert autocorr(x[:, 1], round(lv / v / GRID_S)) == pytest.approx(0.5 / math.e, abs=0.1)
    assert autocorr(x[:, 2], round(lw / v / GRID_S)) == pytest.approx(0.5 / math.e, abs=0.1)
    # the lateral and vertical forms cross zero at xi = 2, the longitudinal never does
    assert autocorr(x[:, 2], round(2 * lw / v / GRID_S)) == pytest.approx(0.0, abs=0.06)
    assert autocorr(x[:, 0], round(2 * lu / v / GRID_S)) > 0.05


def test_dryden_variance_holds_at_a_hovering_airspeed_where_steps_are_tiny() -> None:
    """At 3 m/s one grid step advances xi by 1.5e-4 (u, v) and 6e-4 (w): the exact noise
    covariances must not cancel to garbage, and the variance must not drift."""
    x = series(
        WindConfig(turbulence="moderate", turbulence_length_m=(20.0, 20.0, 5.0), seed=4),
        1500.0,
    )
    assert x.std(axis=0) == pytest.approx(TURBULENCE_SIGMA_M_S["moderate"], rel=0.10)


def test_noise_covariances_are_accurate_for_small_and_large_steps() -> None:
    for x in (1e-9, 1e-5, 0.01, 0.5, 0.999, 1.001, 3.0, 40.0):
        e = math.exp(-x)
        direct = (1.0 - e, 1.0 - e * (1 + x), 1.0 - e * (1 + x + x * x / 2))
        small = (x, x * x / 2, x**3 / 6)  # leading terms of the series
        for m in (0, 1, 2):
            got = _p_tail(x, m)
            assert got > 0.0
            if x >= 0.01:
                assert got == pytest.approx(direct[m], rel=1e-9)
            else:
                assert got == pytest.approx(small[m], rel=2 * x)


def test_turbulence_levels_scale_the_light_sigmas() -> None:
    light = WindConfig(turbulence="light").sigma_m_s
    assert light == (1.06, 1.06, 0.7)
    assert WindConfig(turbulence="moderate").sigma_m_s == pytest.approx([2 * s for s in light])
    assert WindConfig(turbulence="severe").sigma_m_s == pytest.approx([3 * s for s in light])
    custom = WindConfig(turbulence="custom", turbulence_sigma_m_s=(0.5, 0.4, 0.3))
    assert custom.sigma_m_s == (0.5, 0.4, 0.3)


def test_the_same_seed_and_time_give_the_same_wind_whatever_the_rate() -> None:
    cfg = WindConfig(steady_m_s=(2.0, -1.0, 0.0), turbulence="moderate", seed=11)
    slow, fast, odd = make_wind(cfg), make_wind(cfg), make_wind(cfg)
    at = {}
    for k in range(1, 2501):  # 250 Hz for 10 s
        at[k] = slow.update(k * 0.004, ZERO, ZERO)
    for k in range(1, 10001):  # 1 kHz
        w = fast.update(k * 0.001, ZERO, ZERO)
        if k % 4 == 0:
            assert w == at[k // 4]
    for k in range(1, 2500, 7):  # irregular, sparse queries
        assert odd.update(k * 0.004, ZERO, ZERO) == at[k]
    other = make_wind(dataclasses.replace(cfg, seed=12))
    assert other.update(5.0, ZERO, ZERO) != at[1250]


def test_turbulence_axes_follow_the_steady_wind() -> None:
    """u along the steady wind (here east), v across it (north-south), w down."""

    def only(sigma: tuple[float, float, float]) -> np.ndarray:
        cfg = WindConfig(
            steady_m_s=(0.0, 5.0, 0.0),
            turbulence="custom",
            turbulence_sigma_m_s=sigma,
            airspeed_m_s=20.0,
            seed=3,
        )
        return series(cfg, 100.0) - np.array([0.0, 5.0, 0.0])

    for sigma, axis in (((1.0, 0.0, 0.0), 1), ((0.0, 1.0, 0.0), 0), ((0.0, 0.0, 1.0), 2)):
        x = only(sigma)
        assert x[:, axis].std() > 0.3
        others = [i for i in range(3) if i != axis]
        assert np.abs(x[:, others]).max() < 1e-12


def test_the_vehicles_airspeed_sets_the_time_scale() -> None:
    """Flying at 30 m/s through calm air the turbulence changes 10x faster than at the 3 m/s
    floor of a hovering vehicle."""
    cfg = WindConfig(turbulence="light", seed=5)
    lag = round(200.0 / 30.0 / GRID_S)
    fast = series(cfg, 1500.0, velocity=(30.0, 0.0, 0.0))
    hover = series(cfg, 1500.0)
    assert autocorr(fast[:, 0], lag) == pytest.approx(math.exp(-1), abs=0.1)
    assert autocorr(hover[:, 0], lag) > 0.85


def test_calm_air_is_no_wind() -> None:
    assert isinstance(make_wind(WindConfig()), NoWind)


# ---------------------------------------------------------------- the 1-cosine gust


def test_one_minus_cosine_gust_by_duration() -> None:
    amp = (4.0, -2.0, 1.0)
    w = make_wind(WindConfig(gust_amplitude_m_s=amp, gust_start_s=10.0, gust_duration_s=2.0))
    assert w.update(9.999, ZERO, ZERO) == ZERO
    assert w.update(12.001, ZERO, ZERO) == ZERO
    assert w.update(11.0, ZERO, ZERO) == pytest.approx(amp)  # the peak, halfway
    assert w.update(10.5, ZERO, ZERO) == pytest.approx([a / 2 for a in amp])
    # (1 - cos) / 2 throughout, symmetric, and it starts and ends with zero slope
    for s in np.linspace(0.0, 2.0, 41):
        f = 0.5 * (1.0 - math.cos(math.pi * s))
        assert w.update(10.0 + s, ZERO, ZERO) == pytest.approx([a * f for a in amp], abs=1e-12)
    assert w.update(10.01, ZERO, ZERO)[0] < 4.0 * 1e-3


def test_one_minus_cosine_gust_by_length() -> None:
    amp = (0.0, 3.0, 0.0)
    fixed = make_wind(
        WindConfig(gust_amplitude_m_s=amp, gust_start_s=1.0, gust_length_m=20.0, airspeed_m_s=5.0)
    )
    # 20 m crossed at 5 m/s: 4 s, peak at 3 s
    assert fixed.update(3.0, ZERO, ZERO) == pytest.approx(amp)
    assert fixed.update(5.001, ZERO, ZERO) == ZERO
    # at the vehicle's airspeed: flying at 10 m/s through calm air, 20 m take 2 s
    cfg = WindConfig(gust_amplitude_m_s=amp, gust_start_s=1.0, gust_length_m=20.0)
    flying = make_wind(cfg)
    peak = max(
        (flying.update(k * DT, ZERO, (10.0, 0.0, 0.0))[1], k * DT) for k in range(round(6 / DT))
    )
    assert peak[0] == pytest.approx(3.0, abs=1e-3)
    assert peak[1] == pytest.approx(2.0, abs=2 * DT)
    end = make_wind(cfg)
    values = [end.update(k * DT, ZERO, (10.0, 0.0, 0.0))[1] for k in range(round(6 / DT))]
    assert max(k for k, v in enumerate(values) if v > 0) * DT == pytest.approx(3.0, abs=2 * DT)


def test_steady_turbulence_and_gust_add_up() -> None:
    base = dict(steady_m_s=(3.0, 0.0, 0.0), turbulence="light", airspeed_m_s=5.0, seed=2)
    gust = dict(gust_amplitude_m_s=(0.0, 2.0, 0.0), gust_start_s=1.0, gust_duration_s=1.0)
    a = make_wind(WindConfig(**base))
    b = make_wind(WindConfig(**base, **gust))
    for t in (0.5, 1.25, 1.5, 2.5):
        wa, wb = a.update(t, ZERO, ZERO), b.update(t, ZERO, ZERO)
        g = 2.0 * 0.5 * (1.0 - math.cos(2.0 * math.pi * (t - 1.0))) if 1.0 <= t <= 2.0 else 0.0
        assert wb == pytest.approx((wa[0], wa[1] + g, wa[2]), abs=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        (dict(turbulence="custom"), "turbulence_sigma_m_s"),
        (dict(turbulence="light", turbulence_sigma_m_s=(1.0, 1.0, 1.0)), "turbulence_sigma_m_s"),
        (dict(gust_amplitude_m_s=(1.0, 0.0, 0.0)), "gust_start_s"),
        (dict(gust_start_s=1.0), "gust_duration_s"),
        (dict(gust_start_s=1.0, gust_duration_s=1.0, gust_length_m=3.0), "gust_duration_s"),
        (dict(gust_length_m=3.0), "gust_start_s"),
    ],
)
def test_inconsistent_wind_names_the_key(kwargs: dict, key: str) -> None:
    with pytest.raises(ProfileError) as err:
        WindConfig(**kwargs)
    assert err.value.key == key


# ---------------------------------------------------------------- drag on v - wind


def test_drag_pushes_downwind_with_the_documented_size() -> None:
    """A level 1.2 kg vehicle at rest in 3 m/s of wind: (0.05 * 3 + 0.5 * 1.225 * 0.04 * 9)
    N / 1.2 kg = 0.309 m/s^2 downwind (docs/sitl-wind.md)."""
    cfg = VehicleConfig()
    veh = Quadrotor(cfg, (0.0, 0.0, -5.0), 0.0, hovering=True)
    a = veh.drag_accel_ned((3.0, 0.0, 0.0))
    expected = (0.05 * 3.0 + 0.5 * 1.225 * 0.04 * 9.0) / 1.2
    assert a == pytest.approx((expected, 0.0, 0.0), abs=1e-12)
    assert 0.2 <= a[0] <= 0.5
    # quadratic in the relative speed on top of the linear term, along the air's motion
    a2 = veh.drag_accel_ned((0.0, -6.0, 0.0))
    assert a2[1] == pytest.approx(-(0.05 * 6.0 + 0.5 * 1.225 * 0.04 * 36.0) / 1.2)
    # moving with the air: no drag; moving through calm air: drag against the motion
    veh.set_state((0.0, 0.0, -5.0), (3.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), ZERO)
    assert veh.drag_accel_ned((3.0, 0.0, 0.0)) == pytest.approx(ZERO, abs=1e-15)
    assert veh.drag_accel_ned(ZERO) == pytest.approx((-expected, 0.0, 0.0))


def test_drag_is_per_body_axis() -> None:
    """Yawed 90 deg, north wind meets the body's y axis: its coefficients apply."""
    cfg = dataclasses.replace(
        VehicleConfig(), linear_drag_n_s_m=(0.1, 0.3, 0.0), drag_cd_area_m2=(0.0, 0.0, 0.0)
    )
    veh = Quadrotor(cfg, (0.0, 0.0, -5.0), math.pi / 2, hovering=True)
    assert veh.drag_accel_ned((2.0, 0.0, 0.0)) == pytest.approx((0.3 * 2.0 / 1.2, 0.0, 0.0))


def test_quadratic_drag_gives_its_terminal_velocity() -> None:
    cfg = dataclasses.replace(
        VehicleConfig(), linear_drag_n_s_m=(0.0, 0.0, 0.0), drag_cd_area_m2=(0.0, 0.0, 0.06)
    )
    veh = Quadrotor(cfg, (0.0, 0.0, -1e5), 0.0, hovering=False)
    for _ in range(round(60.0 / 0.01)):
        veh.step(0.01, (0.0,) * 4, ZERO)
    v_t = math.sqrt(cfg.mass_kg * G / (0.5 * 1.225 * 0.06))
    assert veh.velocity_ned[2] == pytest.approx(v_t, rel=1e-3)
    # falling in an updraft of 5 m/s: the same airspeed, 5 m/s slower over the ground
    veh.reset((0.0, 0.0, -1e5), 0.0, hovering=False)
    for _ in range(round(60.0 / 0.01)):
        veh.step(0.01, (0.0,) * 4, ZERO, (0.0, 0.0, -5.0))
    assert veh.velocity_ned[2] == pytest.approx(v_t - 5.0, rel=1e-3)


def test_the_accelerometer_feels_the_wind() -> None:
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -5.0), 0.0, hovering=True)
    h = veh.hover_throttle
    veh.step(DT, (h,) * 4, ZERO, (3.0, 0.0, 0.0))
    ax = veh.specific_force_frd[0]
    assert ax == pytest.approx(veh.drag_accel_ned((3.0, 0.0, 0.0))[0], rel=1e-3)
    assert ax > 0.2


def test_wind_does_not_move_a_landed_vehicle() -> None:
    veh = Quadrotor(VehicleConfig(), (1.0, 2.0, 0.0), 0.0, hovering=False)
    for _ in range(500):
        veh.step(DT, (0.2,) * 4, ZERO, (8.0, 0.0, 0.0))
    assert veh.on_ground and veh.position_ned == (1.0, 2.0, 0.0)
    assert veh.drag_accel_ned((8.0, 0.0, 0.0)) == ZERO


def test_an_uncontrolled_hovering_vehicle_drifts_downwind() -> None:
    veh = Quadrotor(VehicleConfig(), (0.0, 0.0, -20.0), 0.0, hovering=True)
    h = veh.hover_throttle
    for _ in range(round(20.0 / DT)):
        veh.step(DT, (h,) * 4, ZERO, (3.0, 0.0, 0.0))
    vx, vy, _ = veh.velocity_ned
    x, y, _ = veh.position_ned
    assert 1.0 < vx < 3.0 and abs(vy) < 1e-9  # towards the air's speed, never past it
    assert x > 15.0 and abs(y) < 1e-9
    # nothing turns it: level, as it started
    assert euler_of(veh.quaternion)[:2] == pytest.approx((0.0, 0.0), abs=1e-9)


def hold_in_wind(wind: WindConfig, seconds: float) -> tuple[Quadrotor, np.ndarray]:
    """The autopilot holding a pose in AUTO_LOITER (an airborne start) in ``wind``, stepped
    as sitl/sim.py steps it; returns the vehicle and its distance (m) from the pose per step."""
    vc = VehicleConfig()
    start, yaw = (1.0, -2.0, -3.0), 0.4
    veh = Quadrotor(vc, start, yaw, hovering=True)
    ap = Autopilot(AutopilotConfig(), vc, default_values(), lambda severity, text: None)
    ap.start_airborne(0.0, start, yaw)
    sensors = Sensors(SensorNoiseConfig())
    air = make_wind(wind)
    t, est, off = 0.0, sensors.measure(veh), []
    for _ in range(round(seconds / DT)):
        m = ap.update(t, est)
        veh.step(DT, m, ZERO, air.update(t, veh.position_ned, veh.velocity_ned))
        t += DT
        est = sensors.measure(veh)
        off.append(math.dist(veh.position_ned, start))
    return veh, np.array(off)


def thrust_direction(q) -> tuple[float, float, float]:
    """-R e3 (NED): where the rotors push."""
    w, x, y, z = q
    return (-2 * (x * z + w * y), -2 * (y * z - w * x), -(1 - 2 * (x * x + y * y)))


def test_position_hold_holds_a_steady_wind_tilted_into_it() -> None:
    wind = (3.0, 4.0, 0.0)  # 5 m/s towards north-east
    veh, off = hold_in_wind(WindConfig(steady_m_s=wind), 25.0)
    assert off[-1] < 0.02  # the velocity loop's integrator takes the drag out
    assert 0.05 < off.max() < 0.5  # it was pushed, and caught
    drag = veh.drag_accel_ned(wind)
    assert math.hypot(drag[0], drag[1]) == pytest.approx(
        (0.05 * 5.0 + 0.5 * 1.225 * 0.04 * 25.0) / 1.2, rel=0.02
    )
    # the rotors push against the wind (south-west) by atan(drag / g)
    tx, ty, tz = thrust_direction(veh.quaternion)
    assert (tx * wind[0] + ty * wind[1]) / 5.0 < 0.0
    assert math.atan2(math.hypot(tx, ty), -tz) == pytest.approx(
        math.atan2(math.hypot(drag[0], drag[1]), G), rel=0.05
    )
    assert math.atan2(ty, tx) == pytest.approx(math.atan2(-wind[1], -wind[0]), abs=0.02)


def test_position_hold_rides_out_turbulence_and_a_gust() -> None:
    """Light turbulence in 3 m/s of steady wind, then at 10 s a 3 m/s gust across it for 2 s:
    pushed about twice as far as by the turbulence, back within 0.1 m once it has passed."""
    calm = WindConfig(steady_m_s=(0.0, -3.0, 0.0), turbulence="light", seed=9)
    gusty = dataclasses.replace(
        calm, gust_amplitude_m_s=(3.0, 0.0, 0.0), gust_start_s=10.0, gust_duration_s=2.0
    )
    _, before = hold_in_wind(calm, 20.0)
    _, off = hold_in_wind(gusty, 20.0)
    k = round(10.0 / DT)
    assert off[:k] == pytest.approx(before[:k], abs=1e-12)  # the same turbulence until then
    span = slice(k, k + round(4.0 / DT))
    assert 2.0 * before[span].max() < off[span].max() < 0.5
    assert off[-round(2.0 / DT) :].max() < 0.1
