"""The servo's hold: still on the truth, whatever the autopilot's velocity estimate is off by."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.daemon import Companion
from companion.link.setpoints import VelocitySetpoint
from companion.profile import load_profile

ROOT = Path(__file__).resolve().parents[2]


def test_the_hold_adds_the_measured_velocity_error_back() -> None:
    """A hovering vehicle whose autopilot reports 0.05 m/s up and 0.1 m/s north: the frames
    show it still, so the hold asks for the estimate's error, which the autopilot's loop flies
    to zero on the truth (a zero target would fly the vehicle at minus the error)."""
    c = Companion(load_profile(ROOT / "config" / "sitl.yaml"))
    np.testing.assert_array_equal(c._hold_setpoint().v_ned, (0.0, 0.0, 0.0))  # not measured
    bias = (0.1, 0.0, -0.05)
    s = np.array([0.2, -0.1, 2.0, 0.0])  # still: the same moments in every frame
    samples = [(k * 20_000, bias) for k in range(151)]
    for k in range(0, 151, 5):
        c._aid.update(k * 20_000, s, 0.0, samples[: k + 1])
    hold = c._hold_setpoint()
    assert isinstance(hold, VelocitySetpoint) and hold.yaw_rate == 0.0
    np.testing.assert_allclose(hold.v_ned, bias, atol=1e-9)
