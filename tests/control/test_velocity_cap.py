"""The velocity form of the setpoint, capped at the NMPC's velocity bound."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.setpoints import rz, velocity_target

V_MAX = np.array([0.45, 0.45, 0.45])


def test_inside_the_bound_the_cap_changes_nothing():
    h, v = np.array([0.5, -0.3, 0.2]), np.array([0.1, 0.2, -0.1])
    free = velocity_target(h, 0.1, 0.7, v, 0.1)
    capped = velocity_target(h, 0.1, 0.7, v, 0.1, V_MAX)
    np.testing.assert_allclose(capped.v_ned, free.v_ned)
    np.testing.assert_allclose(capped.accel_ned, free.accel_ned)


@pytest.mark.parametrize("psi", [0.0, -0.174, 2.0])
def test_a_target_past_the_bound_is_clipped_and_stops_pushing_outwards(psi: float):
    h = np.array([1.5, -1.0, 0.3])
    v = np.array([0.42, -0.44, 0.0])  # x and y end up past the bound, z does not
    t = velocity_target(h, 0.0, psi, v, 0.1, V_MAX)
    v_d = rz(psi).T @ t.v_ned
    ff = rz(psi).T @ t.accel_ned
    np.testing.assert_allclose(v_d[:2], [0.45, -0.45])
    assert v_d[2] == pytest.approx(0.03)
    np.testing.assert_allclose(ff, [0.0, 0.0, 0.3], atol=1e-12)


def test_a_clipped_axis_keeps_a_feed_forward_that_brakes():
    # v_d clipped to +0.45 while the NMPC already brakes (h < 0 after the Coriolis term made
    # v_d exceed the bound): the braking feed-forward stays.
    h, v = np.array([-0.05, 0.0, 0.0]), np.array([0.45, 0.44, 0.0])
    assert velocity_target(h, 0.3, 0.0, v, 0.1).v_ned[0] > 0.45  # uncapped: past the bound
    capped = velocity_target(h, 0.3, 0.0, v, 0.1, V_MAX)
    assert capped.v_ned[0] == pytest.approx(0.45)
    assert capped.accel_ned[0] == pytest.approx(-0.05)
