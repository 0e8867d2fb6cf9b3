"""(h, psidot) -> attitude / velocity targets, checked through their inverses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control import setpoints as sp
from companion.rotations import quat_from_euler

h_comp = st.floats(-2.0, 2.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(h1=h_comp, h2=h_comp, h3=h_comp, psidot=st.floats(-0.3, 0.3), psi=st.floats(-3.1, 3.1))
def test_attitude_and_thrust_produce_the_commanded_h(h1, h2, h3, psidot, psi) -> None:
    h = np.array([h1, h2, h3])
    tgt = sp.attitude_target(h, psidot, psi, delta=0.1, hover_thrust=0.5)
    assert np.linalg.norm(tgt.q) == pytest.approx(1.0)
    tpm = sp.thrust_per_mass_from_normalized(tgt.thrust_normalized, 0.5)
    np.testing.assert_allclose(sp.h_from_attitude(tgt.q, tpm), h, atol=1e-12)
    assert tgt.yaw == pytest.approx(psi + 0.1 * psidot)
    assert tgt.yaw_rate == psidot


def test_hover_is_level_at_hover_thrust() -> None:
    tgt = sp.attitude_target(np.zeros(3), 0.0, 0.7, 0.1, hover_thrust=0.42)
    assert tgt.roll == 0.0 and tgt.pitch == 0.0
    assert tgt.thrust_normalized == pytest.approx(0.42)
    assert tgt.thrust_per_mass == pytest.approx(sp.G)


def test_signs_forward_acceleration_pitches_nose_down_right_rolls_right() -> None:
    fwd = sp.attitude_target(np.array([1.0, 0, 0]), 0, 0, 0.1, 0.5)
    right = sp.attitude_target(np.array([0, 1.0, 0]), 0, 0, 0.1, 0.5)
    assert fwd.pitch < 0 and fwd.roll == 0
    assert right.roll > 0 and right.pitch == 0
    assert right.roll == pytest.approx(math.asin(1.0 / math.hypot(1.0, sp.G)))


def test_quaternion_matches_zyx_rotation() -> None:
    roll, pitch, yaw = 0.1, -0.2, 0.7
    R = sp.rotation_from_quaternion(quat_from_euler(roll, pitch, yaw))
    cr, sr, cp, s_p = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, s_p], [0, 1, 0], [-s_p, 0, cp]])
    np.testing.assert_allclose(R, sp.rz(yaw) @ Ry @ Rx, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    h1=h_comp,
    h2=h_comp,
    h3=h_comp,
    psidot=st.floats(-0.3, 0.3),
    psi=st.floats(-3.1, 3.1),
    vx=st.floats(-0.5, 0.5),
    vy=st.floats(-0.5, 0.5),
    vz=st.floats(-0.5, 0.5),
)
def test_velocity_target_round_trip(h1, h2, h3, psidot, psi, vx, vy, vz) -> None:
    h = np.array([h1, h2, h3])
    v = np.array([vx, vy, vz])
    tgt = sp.velocity_target(h, psidot, psi, v, delta=0.1)
    np.testing.assert_allclose(sp.h_from_velocity_target(tgt, psi), h, atol=1e-12)
    v_d = sp.rz(psi).T @ tgt.v_ned
    f_v = np.array([psidot * vy + h1, -psidot * vx + h2, h3])
    np.testing.assert_allclose(v_d, v + 0.1 * f_v, atol=1e-12)
    assert tgt.yaw_rate == psidot


def test_velocity_move_is_the_targets_change_within_the_bound() -> None:
    v = np.array([0.1, 0.45, -0.2])
    h = np.array([1.0, 1.0, -0.5])
    move = sp.velocity_move(h, 0.0, v, 0.1, np.array([0.5, 0.5, 0.5]))
    # x and z move by h; y reaches the bound 0.5 after 0.05 of its 0.1 m/s.
    np.testing.assert_allclose(move, [1.0, 0.5, -0.5])
    np.testing.assert_allclose(sp.velocity_move(h, 0.0, v, 0.1), h)
