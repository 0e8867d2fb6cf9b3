"""The pure servo step: the NMPC's initial state in the inner loops' settled coordinates."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.servo import (
    VerticalLag,
    bridge_features,
    displacement_ned,
    horizontal_jerk_v,
    measured_accel_v,
    plan_step,
    predict_settled,
    window_mean_velocity,
)

Z_STAR = 1.0
TAU = np.array([0.1, 0.1, 0.05])


def lagged_flight(
    p: np.ndarray, v: np.ndarray, a: np.ndarray, commands: list[np.ndarray], dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true vehicle: each command held ``dt``; the acceleration follows it with TAU."""
    n = 2000
    h = dt / n
    for c in commands:
        for _ in range(n):
            a = a + (c - a) * (1.0 - np.exp(-h / TAU))
            v = v + a * h
            p = p + v * h
    return p, v, a


def nmpc_state(p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """x of a vehicle at p (m, V, relative to above the target) with no yaw: s1 = -p/z*."""
    return np.array([-p[0] / Z_STAR, -p[1] / Z_STAR, -p[2] / Z_STAR, 0.0, *v])


def test_the_settled_state_follows_the_nmpcs_model_exactly():
    rng = np.random.default_rng(3)
    p0 = np.array([-1.0, -0.6, -3.0])
    v0 = rng.uniform(-0.4, 0.4, 3)
    a0 = rng.uniform(-1.5, 1.5, 3)
    commands = [rng.uniform(-1.5, 1.5, 3) for _ in range(4)]
    u0 = np.append(commands[0], 0.0)
    # The settled state now, handed on under the first command for one step ...
    start = predict_settled(nmpc_state(p0, v0), u0, a0, TAU, 0.1, Z_STAR)
    x = start
    for c in commands[1:]:
        x = predict_settled(x, np.append(c, 0.0), np.append(c, 0.0)[:3], 0 * TAU, 0.1, Z_STAR)
    # ... equals the true vehicle's settled state (p + tau v, v + tau a) after all of them.
    p, v, a = lagged_flight(p0, v0, a0, commands, 0.1)
    settled = nmpc_state(p + TAU * v, v + TAU * a)
    np.testing.assert_allclose(x, settled, atol=2e-4)
    # Without the lag taken into account the prediction misses by tau * a.
    naive = nmpc_state(p0, v0)
    for c in commands:
        naive = predict_settled(naive, np.append(c, 0.0), c, 0 * TAU, 0.1, Z_STAR)
    assert np.max(np.abs(naive[4:] - v)) > 0.02


T1, T2 = 0.097, 0.0039  # the SITL's tilt response, moment-matched (config/sitl.yaml)


def second_order_flight(
    p: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray, commands: list, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The true vehicle: each command held ``dt``; T2 a'' + T1 a' + a = h per axis."""
    n = 4000
    h = dt / n
    for c in commands:
        for _ in range(n):
            jd = (c - a - T1 * j) / T2
            j = j + jd * h
            a = a + j * h
            v = v + a * h
            p = p + v * h
    return p, v, a, j


def test_a_second_order_loop_settles_with_the_jerk_term():
    rng = np.random.default_rng(4)
    p0 = np.array([-1.0, -0.6, -3.0])
    v0 = rng.uniform(-0.4, 0.4, 3)
    a0 = rng.uniform(-1.5, 1.5, 3)
    j0 = rng.uniform(-15.0, 15.0, 3)  # a tilt on its way: what a first-order model ignores
    commands = [rng.uniform(-1.5, 1.5, 3) for _ in range(4)]
    tau, tau2 = np.full(3, T1), np.full(3, T2)
    x = predict_settled(nmpc_state(p0, v0), np.append(commands[0], 0.0), a0, tau, 0.1,
                        Z_STAR, jerk_now=j0, tau2_s2=tau2)  # fmt: skip
    for c in commands[1:]:
        x = predict_settled(x, np.append(c, 0.0), c, 0 * tau, 0.1, Z_STAR)
    p, v, a, j = second_order_flight(p0, v0, a0, j0, commands, 0.1)
    settled = nmpc_state(p + T1 * v + T2 * a, v + T1 * a + T2 * j)
    np.testing.assert_allclose(x, settled, atol=2e-4)
    # The first-order coordinates with the same mean delay miss by T2 a' (here > 0.01 m/s).
    first = predict_settled(nmpc_state(p0, v0), np.append(commands[0], 0.0), a0, tau, 0.1, Z_STAR)
    for c in commands[1:]:
        first = predict_settled(first, np.append(c, 0.0), c, 0 * tau, 0.1, Z_STAR)
    assert np.max(np.abs(first[4:6] - settled[4:6])) > 0.01


def test_the_jerk_is_the_change_of_the_tilts_acceleration():
    g_over = 9.8
    samples = []
    for k in range(6):  # roll growing at 0.5 rad/s, sampled at 100 Hz
        roll = 0.05 + 0.5 * 0.01 * k
        samples.append((10_000 * k, (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)))
    jerk = horizontal_jerk_v(samples, 0.0, g_over)
    first = measured_accel_v(samples[3][1], 0.0, g_over)
    last = measured_accel_v(samples[5][1], 0.0, g_over)
    np.testing.assert_allclose(jerk, [0.0, (last[1] - first[1]) / 0.02, 0.0])
    assert jerk[1] == pytest.approx(g_over * 0.5, rel=0.02)  # about g times the roll rate
    assert np.all(horizontal_jerk_v(samples[:2], 0.0, g_over) == 0.0)  # under 20 ms of history


def test_a_bound_kept_by_the_settled_velocity_holds_for_the_true_one():
    rng = np.random.default_rng(5)
    w = np.clip(np.cumsum(rng.normal(0.0, 0.2, 4000)), -0.45, 0.45)  # bang-bang-ish at +-0.45
    v, worst = 0.0, 0.0
    for wk in w:
        v += (wk - v) * (1.0 - math.exp(-0.005 / 0.1))  # v is the low pass of W
        worst = max(worst, abs(v))
    assert worst <= 0.45 + 1e-12
    assert worst > 0.4  # the bound was actually approached


def test_the_velocity_age_is_made_up_with_the_acceleration():
    x = nmpc_state(np.zeros(3), np.array([0.2, 0.0, 0.0]))
    a = np.array([1.0, 0.0, 0.0])
    u = np.array([1.0, 0.0, 0.0, 0.0])
    fresh = predict_settled(x, u, a, TAU, 0.0, Z_STAR)
    old = predict_settled(x, u, a, TAU, 0.0, Z_STAR, velocity_age_s=0.02)
    assert old[4] - fresh[4] == pytest.approx(0.02)
    assert fresh[4] == pytest.approx(0.2 + 0.1 * 1.0)
    assert fresh[0] == pytest.approx(-0.1 * 0.2 / Z_STAR)  # s1 leads by tau s1'


def test_the_window_mean_brought_forward_is_the_newest_velocity_with_less_noise():
    # 50 Hz estimates of a steady acceleration, with white noise of 0.02 m/s.
    a = np.array([1.5, -0.5, 0.8])
    rng = np.random.default_rng(7)
    errors_one, errors_mean = [], []
    for trial in range(400):
        t_us = [1_000_000 + 20_000 * k for k in range(10)]
        true = [np.array([0.1, 0.2, 0.0]) + a * (t - t_us[0]) / 1e6 for t in t_us]
        noisy = [v + rng.normal(0.0, 0.02, 3) for v in true]
        samples = [(t, tuple(v)) for t, v in zip(t_us, noisy, strict=True)]
        mean, back_s = window_mean_velocity(samples, 50_000)
        assert back_s == pytest.approx(0.02)  # 3 samples in 50 ms: their mean is 20 ms back
        estimate = mean + a * back_s
        if trial == 0:  # without the noise it is exact
            exact, _ = window_mean_velocity(
                [(t, tuple(v)) for t, v in zip(t_us, true, strict=True)], 50_000
            )
            np.testing.assert_allclose(exact + a * back_s, true[-1], atol=1e-12)
        errors_one.append(noisy[-1] - true[-1])
        errors_mean.append(estimate - true[-1])
    ratio = np.std(errors_mean) / np.std(errors_one)
    assert ratio == pytest.approx(1 / math.sqrt(3), rel=0.15)
    assert window_mean_velocity([], 50_000) is None


def test_vertical_lag_replays_the_commands_through_a_first_order_lag():
    lag = VerticalLag(0.05)
    assert lag.at(0) == 0.0
    lag.command(0, 2.0)
    assert lag.at(0) == pytest.approx(0.0)
    assert lag.at(50_000) == pytest.approx(2.0 * (1 - math.exp(-1)))
    lag.command(50_000, -1.0)
    mid = 2.0 * (1 - math.exp(-1))
    assert lag.at(100_000) == pytest.approx(-1.0 + (mid + 1.0) * math.exp(-1))
    assert lag.at(10_000_000) == pytest.approx(-1.0)
    lag.reset()
    assert lag.at(200_000) == 0.0
    instant = VerticalLag(0.0)
    instant.command(0, 1.5)
    assert instant.at(0) == 1.5


def test_vertical_lag_starts_each_command_after_the_pure_delay():
    lag = VerticalLag(0.02, delay_s=0.01)
    lag.command(0, 2.0)
    assert lag.at(9_000) == 0.0  # not acting yet
    assert lag.at(30_000) == pytest.approx(2.0 * (1 - math.exp(-1)))
    lag.command(40_000, 0.5)  # braking: the 2.0 still acts until 50 ms
    at_50 = 2.0 * (1 - math.exp(-2.0))
    assert lag.at(45_000) == pytest.approx(2.0 * (1 - math.exp(-45 / 20 + 0.5)))
    assert lag.at(50_000) == pytest.approx(at_50)
    assert lag.at(70_000) == pytest.approx(0.5 + (at_50 - 0.5) * math.exp(-1))
    # Commands closer together than the delay queue up and act in order.
    lag.command(52_000, -1.0)  # acts from 62 ms
    lag.command(55_000, 1.0)  # acts from 65 ms
    at_62 = 0.5 + (at_50 - 0.5) * math.exp(-12 / 20)
    assert lag.at(62_000) == pytest.approx(at_62)
    at_65 = -1.0 + (at_62 + 1.0) * math.exp(-3 / 20)
    assert lag.at(64_000) == pytest.approx(-1.0 + (at_62 + 1.0) * math.exp(-2 / 20))
    assert lag.at(75_000) == pytest.approx(1.0 + (at_65 - 1.0) * math.exp(-10 / 20))
    assert lag.at(1_000_000) == pytest.approx(1.0)


def test_the_plan_input_acting_is_the_one_whose_slot_has_begun():
    # Input k is held over [k delta, (k + 1) delta): 1.6 delta after the plan, input 1 acts
    # (rounding picked input 2, 0.4 delta early), and a plan of 4 inputs ends at 4 delta.
    delta = 100_000
    assert [plan_step(t, delta, 4) for t in (0, 99_999, 100_000, 160_000, 399_999)] == [
        0,
        0,
        1,
        1,
        3,
    ]
    assert plan_step(400_000, delta, 4) is None and plan_step(-1, delta, 4) is None


def test_displacement_integrates_the_velocity_samples():
    samples = [(0, (0.0, 0.0, 0.0)), (100_000, (1.0, -2.0, 0.5)), (200_000, (1.0, -2.0, 0.5))]
    # 0..0.1 s a ramp (mean half), then constant; past the newest sample it is held.
    np.testing.assert_allclose(displacement_ned(samples, 0, 200_000), [0.15, -0.3, 0.075])
    np.testing.assert_allclose(
        displacement_ned(samples, 50_000, 100_000), [0.0375, -0.075, 0.01875]
    )
    np.testing.assert_allclose(displacement_ned(samples, 200_000, 300_000), [0.1, -0.2, 0.05])
    np.testing.assert_allclose(displacement_ned(samples, 300_000, 300_000), 0.0)
    assert np.all(displacement_ned([], 0, 100_000) == 0.0)


@pytest.mark.parametrize(
    ("then", "move", "yaw_then", "yaw_now"),
    [
        ((-1.0, -0.6, -3.0), (0.05, 0.03, 0.04), -0.174, -0.150),
        ((0.8, -0.4, -2.2), (-0.04, 0.02, -0.03), 0.5, 0.47),
        ((0.1, 0.2, -1.1), (0.0, 0.0, 0.0), -3.1, 3.1),  # across +-pi
    ],
)
def test_bridged_features_are_the_features_where_the_vehicle_went(then, move, yaw_then, yaw_now):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "vision"))
    from test_vision_moments import s_of_pose

    now = tuple(a + b for a, b in zip(then, move, strict=True))
    s_then = s_of_pose(then, yaw=yaw_then)
    s_now = s_of_pose(now, yaw=yaw_now)
    bridged = bridge_features(s_then, np.array(move), yaw_then, yaw_now, 1.0)
    np.testing.assert_allclose(bridged[:3], s_now[:3], atol=1e-9)
    assert math.remainder(bridged[3] - s_now[3], math.pi / 2) == pytest.approx(0.0, abs=1e-9)
    if move != (0.0, 0.0, 0.0):  # without the bridge the frame's s is off by the motion
        assert np.max(np.abs(s_then[:3] - s_now[:3])) > 0.02


def test_an_input_sent_is_safe_to_hold_for_its_time():
    from companion.servo import hold_safe_input

    v_max = np.array([0.45, 0.45, 0.43])
    d = np.zeros(3)
    t = 0.2
    # From rest: 2 m/s^2 for 0.2 s is 0.4 m/s, inside: untouched.
    u = np.array([2.0, -2.0, 1.0, 0.2])
    np.testing.assert_array_equal(hold_safe_input(u, np.zeros(3), d, v_max, t), u)
    # At 0.4 m/s outward, only 0.25 m/s^2 more is safe for 0.2 s; inward is free.
    out = hold_safe_input(u, np.array([0.4, 0.4, 0.0]), d, v_max, t)
    assert out[0] == pytest.approx((0.45 - 0.4) / t) and out[1] == -2.0 and out[3] == 0.2
    # A disturbance pushing outward takes its share.
    out = hold_safe_input(u, np.array([0.4, 0.0, 0.0]), np.array([0.1, 0, 0]), v_max, t)
    assert out[0] == pytest.approx((0.45 - 0.4) / t - 0.1)
    # Beyond the bound: at least the braking that brings it back in hold_s.
    out = hold_safe_input(np.array([1.0, 0, 0, 0]), np.array([0.6, 0, 0]), d, v_max, t)
    assert out[0] == pytest.approx((0.45 - 0.6) / t)
    for v in np.linspace(-0.45, 0.45, 7):
        held = hold_safe_input(u, np.array([v, v, v]), d, v_max, t)
        assert np.all(np.abs(np.array([v, v, v]) + held[:3] * t) <= v_max + 1e-12)
