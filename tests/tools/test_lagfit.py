"""The step fits of ``companion calibrate-lag`` (companion/lagfit.py) and its schedule and
safety rules (companion/lag_plan.py), on synthetic responses: first-order-plus-dead-time
steps sampled at the 50 Hz of the profile's telemetry, at a random phase, with noise."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.lag_plan import (
    MAX_TILT_DEG,
    limits_for,
    outside_limits,
    recentre_velocity,
    schedule,
    start_action,
    step_specs,
)
from companion.lagfit import (
    PureDelay,
    StepFit,
    StepFits,
    estimate_lags,
    fit_step,
    fit_steps,
    shared_pure_delay,
)

RATE_HZ = 50.0
TILT = math.radians(3.0)
ANGLE_NOISE = 0.002  # rad: 0.11 deg, 4 % of the 3 deg step (a real IMU's attitude jitter)
VELOCITY_NOISE = 0.01  # m/s


def fopdt_level(t: np.ndarray, t_step: float, amp: float, d: float, tau: float, y0: float = 0.0):
    tp = np.maximum(t - t_step - d, 0.0)
    return y0 + amp * (1.0 - np.exp(-tp / tau))


def fopdt_ramp(t, t_step, amp, d, tau, v0=0.0, a0=0.0):
    tp = np.maximum(t - t_step - d, 0.0)
    return v0 + a0 * (t - t_step) + amp * (tp - tau * (1.0 - np.exp(-tp / tau)))


def samples(rng: np.random.Generator, t_step: float, before: float = 0.3, after: float = 1.0):
    """50 Hz sample times around a step, at a random phase to it."""
    return t_step - before + rng.uniform(0, 1 / RATE_HZ) + np.arange(0, before + after, 1 / RATE_HZ)


@pytest.mark.parametrize(("d", "tau"), [(0.0, 0.1), (0.03, 0.07), (0.05, 0.065), (0.01, 0.02)])
def test_tilt_fit_recovers_delay_tau_and_mean_delay_under_noise(d: float, tau: float) -> None:
    rng = np.random.default_rng(int(1000 * (d + tau)))
    means, delays, taus = [], [], []
    for _ in range(12):
        t = samples(rng, 50.0)
        y = fopdt_level(t, 50.0, -TILT, d, tau, y0=0.01) + rng.normal(0, ANGLE_NOISE, t.size)
        f = fit_step(t, y, 50.0, -TILT, "level", "roll")
        assert f.ok, f.reason
        assert f.gain == pytest.approx(1.0, abs=0.05)
        assert f.rms == pytest.approx(ANGLE_NOISE, rel=0.3)
        means.append(f.mean_delay_s)
        delays.append(f.delay_s)
        taus.append(f.tau_s)
    # Tolerances: 0.002 rad of noise on a 0.052 rad step gives one step's mean delay (the
    # area) a standard deviation of about 5 ms (its final value's noise over the integrated
    # time): each within 15 ms, the median of 12 (the tool takes the median of its 16 tilt
    # steps) within 5 ms; the split into delay and tau trades off (the curvature at the start
    # is 2-3 samples) but each median stays within 15 ms.
    assert np.max(np.abs(np.array(means) - (d + tau))) < 0.015
    assert np.median(means) == pytest.approx(d + tau, abs=0.005)
    assert np.median(delays) == pytest.approx(d, abs=0.015)
    assert np.median(taus) == pytest.approx(tau, abs=0.015)


def test_thrust_fit_recovers_the_lag_of_the_acceleration_from_the_velocity() -> None:
    """The velocity of a thrust step: it accelerated at a0 before (hover thrust a little off),
    and the acceleration then follows the step with a 4 ms delay and 20 ms time constant
    (the SITL's motors)."""
    rng = np.random.default_rng(7)
    means, delays = [], []
    for amp in (-0.78, 1.57, -0.78) * 4:
        t = samples(rng, 20.0)
        v = fopdt_ramp(t, 20.0, amp, 0.004, 0.02, v0=0.2, a0=0.05)
        f = fit_step(t, v + rng.normal(0, VELOCITY_NOISE, t.size), 20.0, amp, "ramp", "thrust")
        assert f.ok, f.reason
        assert f.gain == pytest.approx(1.0, abs=0.1)
        means.append(f.mean_delay_s)
        delays.append(f.delay_s)
    # 0.01 m/s of noise against a lag worth 0.78 * 0.024 = 0.019 m/s: one step's mean delay
    # (the settled offset) has a standard deviation of about 11 ms, so each is within 35 ms
    # and the median of 12 within 8 ms; the delay alone is barely identifiable at 50 Hz (its
    # median within 12 ms).
    assert np.max(np.abs(np.array(means) - 0.024)) < 0.035
    assert np.median(means) == pytest.approx(0.024, abs=0.008)
    assert np.median(delays) == pytest.approx(0.004, abs=0.012)


def test_a_step_with_no_response_is_flagged_not_fitted() -> None:
    rng = np.random.default_rng(3)
    t = samples(rng, 10.0)
    still = fit_step(t, rng.normal(0, ANGLE_NOISE, t.size), 10.0, TILT, "level", "pitch")
    assert not still.ok and "no response" in still.reason
    # The wrong way (a sign error, or something else moving the vehicle) is not a response.
    y = fopdt_level(t, 10.0, -TILT, 0.02, 0.08) + rng.normal(0, ANGLE_NOISE, t.size)
    backwards = fit_step(t, y, 10.0, TILT, "level", "pitch")
    assert not backwards.ok and backwards.gain < 0
    # Noise ten times the step: not a first-order step, whatever the gain.
    y = fopdt_level(t, 10.0, TILT, 0.02, 0.08) + rng.normal(0, 10 * TILT, t.size)
    assert not fit_step(t, y, 10.0, TILT, "level", "pitch").ok
    v = rng.normal(0, VELOCITY_NOISE, t.size)
    flat = fit_step(t, v, 10.0, -0.78, "ramp", "thrust")
    assert not flat.ok and "no response" in flat.reason


def test_too_few_samples_is_flagged() -> None:
    t = np.array([0.0, 0.02, 0.04, 0.06])
    f = fit_step(t, np.zeros(4), 0.01, TILT)
    assert not f.ok and "too few samples" in f.reason


def test_thrust_steps_together_resolve_a_pure_delay_only_when_the_data_show_one() -> None:
    rng = np.random.default_rng(5)

    def windows(d: float, noise: float) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        for amp in (-0.78, 1.57, -0.78):
            t = samples(rng, 0.0)
            out.append((t, fopdt_ramp(t, 0.0, amp, d, 0.02) + rng.normal(0, noise, t.size)))
        return out

    # 1 mm/s of noise: a 12 ms transport delay before a 20 ms lag is seen, and measured to
    # 5 ms (the trade between delay and lag; every one of 30 seeds tried).
    sharp = shared_pure_delay(windows(0.012, 0.001))
    assert sharp.resolved and sharp.delay_s == pytest.approx(0.012, abs=0.005)
    assert sharp.tau_s == pytest.approx(0.02, abs=0.006)
    # 1 cm/s and no delay: whatever the best fit's delay, it is no better than none.
    blurred = shared_pure_delay(windows(0.0, VELOCITY_NOISE))
    assert not blurred.resolved and blurred.statistic < 3.84


def _fit(axis: str, mean: float, delay: float, ok: bool = True) -> StepFit:
    return StepFit(axis, TILT, 0.0, delay, mean - delay, mean, 1.0, 0.001, 60, ok)


TILT_FITS = [_fit("roll", 0.104, 0.05), _fit("roll", 0.108, 0.05), _fit("pitch", 0.106, 0.05)]
TILT_FITS.append(_fit("pitch", 0.5, 0.3, ok=False))  # flagged: not used
THRUST_FITS = [_fit("thrust", 0.022, 0.004), _fit("thrust", 0.026, 0.006), _fit("thrust", 0.03, 0)]


def test_estimate_splits_each_mean_delay_into_the_shared_pure_delay_and_a_lag() -> None:
    est = estimate_lags(StepFits(TILT_FITS, THRUST_FITS, PureDelay(0.004, 0.022, 12.0, True)))
    assert est.attitude_mean_delay_s == pytest.approx(0.106)
    assert est.thrust_mean_delay_s == pytest.approx(0.026)
    assert est.actuation_delay_s == pytest.approx(0.004) and est.pure_delay_resolved
    # lag + delay = the measured mean delay of each axis: the servo leads by the lag and
    # predicts over the delay, so the delay must not be inside the lag as well.
    assert est.attitude_lag_s + est.actuation_delay_s == pytest.approx(0.106)
    assert est.thrust_lag_s + est.actuation_delay_s == pytest.approx(0.026)
    assert est.per_axis_mean_delay_s == {"pitch": pytest.approx(0.106), "roll": 0.106}
    assert any("not used" in w for w in est.warnings)


def test_an_unresolved_pure_delay_is_zero_and_said_so() -> None:
    est = estimate_lags(StepFits(TILT_FITS, THRUST_FITS, PureDelay(0.013, 0.01, 1.8, False)))
    assert est.actuation_delay_s == 0.0 and not est.pure_delay_resolved
    assert est.attitude_lag_s == pytest.approx(0.106)
    assert est.thrust_lag_s == pytest.approx(0.023)  # the joint fit's d + tau, whole
    assert any("do not resolve a pure delay" in w for w in est.warnings)
    quiet = estimate_lags(StepFits(TILT_FITS, THRUST_FITS, PureDelay(0.0, 0.02, 0.0, False)))
    assert not any("pure delay" in w for w in quiet.warnings)


def test_no_usable_step_is_an_error_not_a_guess() -> None:
    pure = PureDelay(0.0, 0.02, 0.0, False)
    with pytest.raises(ValueError, match="thrust"):
        estimate_lags(StepFits(TILT_FITS, [_fit("thrust", 0.02, 0.0, ok=False)], None))
    with pytest.raises(ValueError, match="tilt"):
        estimate_lags(StepFits([], THRUST_FITS, pure))


def test_schedule_alternates_signs_recentres_after_pairs_and_ends_with_thrust_doublets():
    segs = schedule(TILT, 3, 1.0, 0.08)
    tilts = [s for s in segs if s.step in ("roll", "pitch") and (s.roll_rad or s.pitch_rad)]
    assert [round(s.roll_rad or s.pitch_rad, 6) for s in tilts] == [
        round(v, 6) for v in (TILT, -TILT, TILT) * 2
    ]
    assert all(abs(s.roll_rad) <= TILT and abs(s.pitch_rad) <= TILT for s in segs)
    # Every step starts from a segment of the same kind (no fit across a recentre).
    for prev, seg in itertools.pairwise(segs):
        if seg.step is not None:
            assert prev.kind == "attitude"
    assert [s.thrust_offset for s in segs if s.step == "thrust"] == [0.08, -0.08, 0, -0.08, 0.08, 0]
    assert not any(s.hold_altitude for s in segs if s.step == "thrust")
    assert segs[-1].kind == "recentre"
    # More doublets alternate in sign and are recentred after every pair: the open-loop
    # collective never runs for more than two doublets.
    more = schedule(TILT, 1, 1.0, 0.08, doublets=3)
    assert [s.thrust_offset for s in more if s.step == "thrust"] == [
        0.08, -0.08, 0, -0.08, 0.08, 0, 0.08, -0.08, 0
    ]  # fmt: skip
    open_loop = 0
    for s in more:
        open_loop = open_loop + 1 if s.step == "thrust" else 0
        assert open_loop <= 6
    assert more[-1].kind == "recentre"
    with pytest.raises(ValueError, match="doublets"):
        schedule(TILT, 1, 1.0, 0.08, doublets=0)
    with pytest.raises(ValueError):
        schedule(math.radians(MAX_TILT_DEG + 0.1), 2, 1.0, 0.08)


def test_the_steps_of_a_flown_schedule_are_fitted_from_recorded_samples() -> None:
    """A recording as the flight makes it (segment start times, attitude and velocity on the
    autopilot clock) through step_specs and fit_steps: each step found with its amplitude."""
    segs = schedule(TILT, 2, 1.0, 0.08)
    rng = np.random.default_rng(11)
    starts, t = [], 100.0
    for s in segs:
        starts.append(int(t * 1e6))
        t += s.duration_s if s.kind == "attitude" else 2.0
    specs = step_specs(segs, starts)
    assert [s.axis for s in specs] == ["roll"] * 4 + ["pitch"] * 4 + ["thrust"] * 6
    assert [s.amplitude for s in specs[:4]] == pytest.approx([TILT, -TILT, -TILT, TILT])
    assert [s.amplitude for s in specs[8:]] == pytest.approx(
        [-0.784, 1.568, -0.784, 0.784, -1.568, 0.784]
    )
    times = np.arange(100.0, t, 1 / RATE_HZ)
    roll, pitch, vz = np.zeros_like(times), np.zeros_like(times), np.zeros_like(times)
    for spec in specs:
        ts = spec.t_step_us / 1e6
        if spec.axis == "roll":
            roll += fopdt_level(times, ts, spec.amplitude, 0.01, 0.09)
        elif spec.axis == "pitch":
            pitch += fopdt_level(times, ts, spec.amplitude, 0.01, 0.09)
        else:
            vz += fopdt_ramp(times, ts, spec.amplitude, 0.004, 0.02)
    roll += rng.normal(0, ANGLE_NOISE, times.size)
    attitude = [(int(tt * 1e6), r, p) for tt, r, p in zip(times, roll, pitch, strict=True)]
    velocity = [(int(tt * 1e6), (0.0, 0.0, v)) for tt, v in zip(times, vz, strict=True)]
    fits = fit_steps(specs, attitude, velocity)
    steps = [*fits.tilt, *fits.thrust]
    assert len(steps) == 14 and all(f.ok for f in steps), [f.reason for f in steps]
    est = estimate_lags(fits)
    assert est.attitude_mean_delay_s == pytest.approx(0.1, abs=0.004)
    assert est.thrust_mean_delay_s == pytest.approx(0.024, abs=0.002)
    # Noise-free velocity: the 4 ms before the thrust acts is resolved.
    assert est.pure_delay_resolved and est.actuation_delay_s == pytest.approx(0.004, abs=0.002)


def test_start_needs_a_flying_vehicle_or_permission_to_arm() -> None:
    assert start_action(auto=False, armed=True, in_air=True) == "fly"
    assert start_action(auto=True, armed=False, in_air=False) == "take_off"
    refused = start_action(auto=False, armed=False, in_air=False)
    assert "supervisor.auto is false" in refused
    assert "armed on the ground" in start_action(auto=True, armed=True, in_air=False)


def test_limits_stop_what_a_healthy_step_never_reaches() -> None:
    lim = limits_for(TILT, 1.0)
    start = (0.0, 0.0, -3.0)
    # A +- pair at 3 deg for 1 s travels about 1 m at 0.5 m/s: inside.
    assert outside_limits(lim, TILT, 0.0, (1.0, 0.0, -3.0), start, (0.5, 0, 0)) is None
    assert "tilt" in outside_limits(lim, math.radians(15), 0.0, start, start, (0, 0, 0))
    assert "from the start" in outside_limits(lim, 0, 0, (5.0, 0, -3.0), start, (0, 0, 0))
    assert "height" in outside_limits(lim, 0, 0, (0, 0, -5.5), start, (0, 0, 0))
    assert "speed" in outside_limits(lim, 0, 0, start, start, (3.0, 0, 0))


def test_recentre_points_home_and_is_capped() -> None:
    v = recentre_velocity((3.0, -4.0, -3.0), (0.0, 0.0, -3.0))
    assert math.hypot(*v) == pytest.approx(0.8)
    assert v[0] < 0 < v[1] and v[2] == 0.0
    assert recentre_velocity((0.1, 0.0, -3.0), (0.0, 0.0, -3.0)) == pytest.approx((-0.1, 0, 0))


def second_order_level(t: np.ndarray, t_step: float, amp: float, t1: float, t2: float):
    """Step response of 1 / (1 + t1 s + t2 s^2), underdamped (t1^2 < 4 t2)."""
    wn, zeta = 1.0 / math.sqrt(t2), t1 / (2.0 * math.sqrt(t2))
    wd = wn * math.sqrt(1.0 - zeta * zeta)
    tp = np.maximum(t - t_step, 0.0)
    decay = np.exp(-zeta * wn * tp) * (np.cos(wd * tp) + zeta * wn / wd * np.sin(wd * tp))
    return amp * (1.0 - decay)


@pytest.mark.parametrize(("t1", "t2"), [(0.107, 0.0043), (0.08, 0.002)])
def test_tilt_second_moment_recovers_t2_of_a_second_order_loop(t1: float, t2: float) -> None:
    rng = np.random.default_rng(int(1e4 * t2))
    fits = []
    for _ in range(16):
        t = samples(rng, 50.0)
        y = second_order_level(t, 50.0, TILT, t1, t2) + rng.normal(0, ANGLE_NOISE, t.size)
        fits.append(fit_step(t, y, 50.0, TILT, "level", "pitch"))
    assert all(f.ok for f in fits), [f.reason for f in fits]
    # Tolerances: the second moment weighs the final value's noise by t: one step's T2 has a
    # standard deviation of 0.9e-3 s^2 here (0.002 rad on a 3 deg step), the median of 16 (the
    # tool's tilt steps) erred by at most 0.8e-3 in 30 trials: 1e-3 s^2, a few mm/s of W at
    # the 10-20 m/s^3 of jerk a hard tilt change makes.
    assert np.median([f.mean_delay_s for f in fits]) == pytest.approx(t1, abs=0.005)
    assert np.median([f.t2_s2 for f in fits]) == pytest.approx(t2, abs=1e-3)
    # A first-order lag of the same mean delay has T2 = 0: the figure tells them apart.
    first = fit_step(t, fopdt_level(t, 50.0, TILT, 0.0, t1), 50.0, TILT, "level", "pitch")
    assert abs(first.t2_s2) < 5e-4
