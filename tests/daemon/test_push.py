"""The push observer: the vehicle's whole push (m/s^2, NED) from its velocity and attitude, which
the settled coordinates and, in velocity output, the real-image rows' tilt take."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from companion.control.setpoints import attitude_target
from companion.daemon import Companion
from companion.link.state import AttitudeSample
from companion.profile import load_profile

ROOT = Path(__file__).resolve().parents[2]
PUSH = np.array([0.6, -0.4, 0.0])  # m/s^2, NED


def _hovering_in_the_push(mode: str) -> Companion:
    """A companion whose vehicle has hovered still for 8 s (yaw 0: V is NED), tilted so that
    its thrust cancels PUSH, the servo having sent that tilt."""
    p = load_profile(ROOT / "config" / "sitl.yaml")
    output = dataclasses.replace(p.control.output, mode=mode)
    p = dataclasses.replace(p, control=dataclasses.replace(p.control, output=output))
    c = Companion(p)
    c._push.seed_pending = False  # observed from still, not seeded
    hover = attitude_target(-PUSH, 0.0, 0.0, p.control.delta_s, p.control.output.hover_thrust)
    c._last_sent = np.array([*-PUSH, 0.0])
    st = c.link.state
    for k in range(81):
        t_us = 1_000_000 + k * 100_000
        st.attitude = AttitudeSample(t_us, hover.q)
        st.velocity_ned, st.velocity_time_us = (0.0, 0.0, 0.0), t_us
        st.velocity_samples.append((t_us, (0.0, 0.0, 0.0)))
        c._vertical.command(t_us, 0.0)
        c._observe_push(t_us, 0.0)
    return c


@pytest.mark.parametrize("mode", ["attitude", "velocity"])
def test_a_vehicle_still_in_a_push_is_still_in_settled_coordinates(mode: str) -> None:
    """W = v + tau a takes the thrust's acceleration and the push: still, W is 0. With the
    thrust's alone it was -tau PUSH (0.07 m/s here), which the NMPC flew as a standing offset."""
    c = _hovering_in_the_push(mode)
    np.testing.assert_allclose(c._push.estimate, PUSH, atol=0.02)
    t_us = 1_000_000 + 80 * 100_000
    x = np.array([0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    w = c._settled(x, t_us, 0.0)
    np.testing.assert_allclose(w[4:], 0.0, atol=0.005)
    assert np.max(np.abs(c.profile.servo.attitude_lag_s * PUSH)) > 0.05  # what it was off by


def test_the_rows_tilt_is_the_push_in_velocity_output_and_the_estimate_in_attitude() -> None:
    """In velocity output the autopilot's integrator holds the push and its attitude carries
    all of it, whatever the servo's estimate of the loop's shortfall (here none); in attitude
    output the attitude is that of u less the disturbance estimate."""
    c = _hovering_in_the_push("velocity")
    np.testing.assert_allclose(c._tilt(0.0), PUSH, atol=0.02)
    c = _hovering_in_the_push("attitude")
    c._disturbance._d = np.array([0.3, 0.1, 0.0])
    np.testing.assert_allclose(c._tilt(0.0), [0.3, 0.1, 0.0])


@pytest.mark.parametrize("mode", ["attitude", "velocity"])
def test_an_engagement_starts_from_the_push_the_attitude_carries(mode: str) -> None:
    """The first servo tick after priming: the vehicle hovers tilted against PUSH (the
    autopilot's hold). Both estimates start there in attitude output, so the attitude sent
    for u = 0 is the one held (started from none it levelled the vehicle and the push took it
    to 0.68 m/s); velocity output's loop-shortfall estimate starts from none."""
    p = load_profile(ROOT / "config" / "sitl.yaml")
    output = dataclasses.replace(p.control.output, mode=mode)
    p = dataclasses.replace(p, control=dataclasses.replace(p.control, output=output))
    c = Companion(p)
    hover = attitude_target(-PUSH, 0.0, 0.0, p.control.delta_s, p.control.output.hover_thrust)
    t_us = 5_000_000
    c.link.state.attitude = AttitudeSample(t_us, hover.q)
    c.link.state.velocity_ned, c.link.state.velocity_time_us = (0.0, 0.0, 0.0), t_us
    c._observe_push(t_us, 0.0)
    np.testing.assert_allclose(c._push.estimate, PUSH, atol=0.01)
    expected = PUSH if mode == "attitude" else np.zeros(3)
    np.testing.assert_allclose(c._disturbance.estimate, expected, atol=0.01)
    assert not c._push.seed_pending
