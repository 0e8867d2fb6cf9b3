"""A starved companion computes no input from an old state: it flies the plan while it is
valid, then holds (servo.max_state_age_s, servo.max_open_loop_s)."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from companion.daemon import Companion
from companion.link.modes import modes_for
from companion.link.setpoints import AttitudeSetpoint, VelocitySetpoint
from companion.link.state import AttitudeSample
from companion.profile import load_profile
from companion.supervisor.machine import State
from companion.vision.pipeline import FeatureResult

ROOT = Path(__file__).resolve().parents[2]
T0 = 50_000_000  # autopilot us


def _companion(capture_latency_s: float = 0.0, predict_latency: bool = False) -> Companion:
    p = load_profile(ROOT / "config" / "sitl.yaml")
    # A solve is late only past 5 delta here: these tests are about the state's age, and a
    # loaded host (a suite beside a CPU hog) turned a fresh state's solve late.
    servo = dataclasses.replace(
        p.servo,
        predict_latency=predict_latency,
        prepare_next_solve=False,
        status_rate_hz=0.0,
        late_fraction=5.0,
    )
    source = dataclasses.replace(p.vision.source, capture_latency_s=capture_latency_s)
    vision = dataclasses.replace(p.vision, source=source)
    c = Companion(dataclasses.replace(p, servo=servo, vision=vision))
    c.nmpc = c._build_nmpc()
    return c


@pytest.fixture(scope="module")
def companion() -> Companion:
    return _companion()


class Vehicle:
    """The companion's view at autopilot time ``now``: a hover 0.3 m off the target, a frame
    ``frame_age_s`` and a velocity estimate ``velocity_age_s`` old; what it sends."""

    def __init__(self, c: Companion) -> None:
        self.c, self.now, self.sent = c, T0, []
        c.link.set_setpoint = lambda sp, immediate=True: self.sent.append(sp)
        c.link.autopilot_time_us = lambda local_s=None: self.now

    def tick(self, now_us: int, frame_age_s: float, velocity_age_s: float = 0.02):
        self.now = now_us
        st = self.c.link.state
        st.attitude = AttitudeSample(now_us - 10_000, (1.0, 0.0, 0.0, 0.0))
        st.velocity_ned, st.velocity_time_us = (0.0, 0.0, 0.0), now_us - int(velocity_age_s * 1e6)
        s = np.array([0.3, 0.0, 1.0, 0.0])
        self.c._feature = FeatureResult(s, now_us - int(frame_age_s * 1e6), now_us // 100_000)
        asyncio.run(self.c._servo(now_us, {}))
        return self.sent[-1]


def test_a_fresh_state_is_solved_and_a_stale_one_flies_the_plan_then_holds(companion) -> None:
    c = companion
    v = Vehicle(c)
    solves = c.stats.solves
    assert isinstance(v.tick(T0, 0.05), AttitudeSetpoint)  # solved: the SITL profile's output
    assert c.stats.solves == solves + 1 and c.stats.holds == 0
    # 0.1 s on, the frame is 0.3 s old: no solve, the plan (0.15 s past its state) flies on.
    assert isinstance(v.tick(T0 + 100_000, 0.3), AttitudeSetpoint)
    assert c.stats.solves == solves + 1 and c.stats.stale_ticks == 1 and c.stats.holds == 0
    # 0.5 s on, the plan is 0.55 s past its state's measurement: hold, on the truth.
    hold = v.tick(T0 + 500_000, 0.7)
    assert isinstance(hold, VelocitySetpoint) and c.stats.holds == 1
    np.testing.assert_allclose(hold.v_ned, c._aid.error)
    # A stale velocity estimate counts as a stale state too, and with no valid plan: hold.
    assert isinstance(v.tick(T0 + 600_000, 0.05, velocity_age_s=0.4), VelocitySetpoint)
    assert c.stats.solves == solves + 1 and c.stats.holds == 2
    # Fresh again: solved again.
    assert isinstance(v.tick(T0 + 700_000, 0.05), AttitudeSetpoint)
    assert c.stats.solves == solves + 2


def test_on_arducopter_in_attitude_output_the_hold_is_level(companion) -> None:
    """ArduCopter flies velocity targets in GUIDED and attitude ones in GUIDED_NOGPS: a hold
    per starved tick stays an attitude target (level, hover thrust, with no disturbance
    estimate), no mode switch."""
    c = companion
    c._disturbance.reset()
    modes = c.link.modes
    c.link.modes = modes_for("arducopter")
    try:
        v = Vehicle(c)
        holds = c.stats.holds
        hold = v.tick(T0 + 5_000_000, 0.7)
    finally:
        c.link.modes = modes
    assert c.stats.holds == holds + 1
    assert isinstance(hold, AttitudeSetpoint)
    np.testing.assert_allclose(hold.q, (1.0, 0.0, 0.0, 0.0), atol=1e-12)
    assert hold.thrust == c.profile.control.output.hover_thrust


def test_in_a_push_the_hold_cancels_the_disturbance_estimate(companion) -> None:
    """A disturbance estimate d (NED) of 0.6 m/s^2 north, 0.3 east: PX4's hold is zero velocity
    with -d as its feed-forward (its velocity integrator starts at zero after attitude
    targets); ArduCopter's velocity hold has none (it would integrate it into the target), and
    its attitude hold leans into the push (pitch forward-down is negative, roll right is
    positive: against north, pitch up; against east, roll left), at the thrust that holds
    height."""
    c = companion
    d = np.array([0.6, 0.3, 0.0])
    c._disturbance._d = d.copy()
    modes = c.link.modes
    try:
        hold = c._hold_setpoint()
        assert isinstance(hold, VelocitySetpoint)
        np.testing.assert_allclose(hold.accel_ned, -d)
        c.link.modes = modes_for("arducopter")
        assert c._hold_setpoint().accel_ned is None
        v = Vehicle(c)
        tilted = v.tick(T0 + 9_000_000, 0.7)
    finally:
        c.link.modes = modes
        c._disturbance.reset()
    assert isinstance(tilted, AttitudeSetpoint)
    w, x, y, z = tilted.q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(2 * (w * y - z * x))
    # The attitude whose thrust gives -d: tan(pitch) = d_n / g, sin(roll) = -d_e / (T/m).
    assert pitch == pytest.approx(np.arctan(0.6 / 9.8), abs=1e-3)
    assert roll == pytest.approx(-np.arcsin(0.3 / np.linalg.norm([0.6, 0.3, 9.8])), abs=1e-3)
    assert tilted.thrust > c.profile.control.output.hover_thrust


def test_a_cameras_own_latency_is_not_staleness() -> None:
    """A video stream 0.3 s late by design (vision.source.capture_latency_s): its frames, 0.4 s
    old at the tick, are solved on; 0.6 s old (0.3 s beyond its latency) they are not."""
    c = _companion(capture_latency_s=0.3)
    v = Vehicle(c)
    assert isinstance(v.tick(T0, 0.4), AttitudeSetpoint) and c.stats.solves == 1
    assert c.stats.stale_ticks == 0
    v.tick(T0 + 100_000, 0.6)
    assert c.stats.stale_ticks == 1 and c.stats.solves == 1


def test_inputs_after_a_late_one_are_safe_to_hold_for_that_long_too() -> None:
    """An input applied 0.35 s after the previous one (a CPU quota froze the companion) makes
    the next inputs safe to hold 0.25 s longer than servo.hold_safe_s; the stretch relaxes
    back over a few seconds of inputs on time."""
    c = _companion()
    hold_s, delta = c.profile.servo.hold_safe_s, c.profile.control.delta_s
    v_max = float(c.profile.control.bounds.v_max[0])
    v_v = np.array([v_max - 0.1, 0.0, 0.0])  # 0.1 m/s of room towards +x
    push = np.array([float(c.nmpc.u_max[0]), 0.0, 0.0, 0.0])

    t = [T0]

    def sent_after(gaps_s: list[float]) -> float:
        for gap in gaps_s:
            t[0] += round(gap * 1e6)
            c._note_gap(t[0])
        return float(c._sent(push, 0.0, v_v)[0])

    on_time = sent_after([delta] * 3)
    assert on_time == pytest.approx(0.1 / hold_s)  # clipped by hold_safe_s alone
    starved = sent_after([0.35])
    assert starved == pytest.approx(0.1 / (hold_s + 0.35 - delta), rel=1e-6)
    assert c.stats.input_gap_ms_max == pytest.approx(350.0)
    recovered = sent_after([delta] * 200)  # 20 s of inputs on time
    assert recovered == pytest.approx(on_time, rel=1e-3)


def test_a_supervisor_hold_between_inputs_is_no_starved_gap() -> None:
    """Target lost for 2 s (the supervisor's hold streamed meanwhile): the servo's next input
    is clipped by servo.hold_safe_s alone, not by a 2 s gap."""
    c = _companion()
    hold_s = c.profile.servo.hold_safe_s
    v_v = np.array([float(c.profile.control.bounds.v_max[0]) - 0.1, 0.0, 0.0])
    push = np.array([float(c.nmpc.u_max[0]), 0.0, 0.0, 0.0])
    c._note_gap(T0)
    c.link.set_setpoint = lambda sp, immediate=True: None
    c.link.autopilot_time_us = lambda local_s=None: T0 + 1_000_000
    asyncio.run(c._tick(T0 + 1_000_000))  # not servoing: the supervisor's setpoint
    c._note_gap(T0 + 2_000_000)
    assert float(c._sent(push, 0.0, v_v)[0]) == pytest.approx(0.1 / hold_s)


def test_a_plan_flown_on_is_safe_to_hold_for_the_velocity_its_lag_still_holds() -> None:
    """The follower sends a plan's next input with the velocity the attitude lag has in store
    (v + tau a), as a tick does: at 0.2 m/s, tilted for 2 m/s^2, a push is clipped to what
    keeps the settled velocity inside v_max, not the bare 0.2 m/s (beside two CPU hogs a plan
    flown through busy ticks so reached 0.72 m/s against the 0.5 bound)."""
    c = _companion(predict_latency=True)
    sv, hold_s = c.profile.servo, c.profile.servo.hold_safe_s
    v_max = float(c.profile.control.bounds.v_max[0])
    delta_us = round(c.profile.control.delta_s * 1e6)
    now = T0 + delta_us
    c.link.autopilot_time_us = lambda local_s=None: now
    c.link.set_setpoint = lambda sp, immediate=True: None
    theta = -0.2  # nose down: accelerating north (+x of V at yaw 0)
    st = c.link.state
    st.attitude = AttitudeSample(now, (np.cos(theta / 2), 0.0, np.sin(theta / 2), 0.0))
    st.velocity_ned, st.velocity_time_us = (0.2, 0.0, 0.0), now
    c._feature = FeatureResult(np.array([0.3, 0.0, 1.0, 0.0]), now, 1)
    c._last_sent = np.zeros(4)
    c._plan_measured_us = T0
    c.supervisor.state = State.SERVOING
    push = float(c.nmpc.u_max[0])
    plan = np.array([[0.0, 0.0, 0.0, 0.0], [push, 0.0, 0.0, 0.0]])
    asyncio.run(c._follow_plan(plan, T0))
    a_x = 9.8 * np.tan(-theta)
    settled = 0.2 + sv.attitude_lag_s * a_x
    assert c._last_sent[0] == pytest.approx((v_max - settled) / hold_s, abs=0.02)
    assert c._last_sent[0] < 0.8 * (v_max - 0.2) / hold_s  # the bare velocity's clip
