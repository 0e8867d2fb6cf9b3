"""Attitude history: slerp at the capture time, and no guessing outside the history."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from companion.vision.attitude import (
    AttitudeHistory,
    AttitudeTooNewError,
    AttitudeTooOldError,
    AttitudeUnavailableError,
)
from companion.vision.geometry import euler_to_quat, matrix_to_euler, quat_to_matrix


def _scipy(q_wxyz):
    w, x, y, z = q_wxyz
    return Rotation.from_quat([x, y, z, w])


def test_frame_between_samples_uses_the_slerped_attitude():
    h = AttitudeHistory()
    q0 = euler_to_quat(0.1, -0.2, 0.5)
    q1 = euler_to_quat(0.3, 0.1, 0.9)
    h.append(1_000_000, q0)
    h.append(1_020_000, q1)
    q = h.at(1_005_000)
    ref = Slerp([0.0, 1.0], Rotation.concatenate([_scipy(q0), _scipy(q1)]))(0.25)
    np.testing.assert_allclose(quat_to_matrix(q), ref.as_matrix(), atol=1e-12)
    # Not either endpoint: the interpolation is real.
    assert np.abs(quat_to_matrix(q) - quat_to_matrix(q0)).max() > 1e-3
    assert np.abs(quat_to_matrix(q) - quat_to_matrix(q1)).max() > 1e-3


def test_slerp_takes_the_short_way_and_ignores_quaternion_sign():
    h = AttitudeHistory()
    h.append(0, euler_to_quat(0.0, 0.0, 3.0))
    h.append(10_000, -euler_to_quat(0.0, 0.0, -3.0))  # 0.283 rad away across +-pi
    _, _, yaw = matrix_to_euler(quat_to_matrix(h.at(5_000)))
    assert abs(abs(yaw) - np.pi) < 1e-9


def test_sample_times_are_exact():
    h = AttitudeHistory()
    qs = [euler_to_quat(0.01 * k, -0.02 * k, 0.03 * k) for k in range(5)]
    for k, q in enumerate(qs):
        h.append(k * 20_000, q)
    for k, q in enumerate(qs[:-1]):
        np.testing.assert_allclose(quat_to_matrix(h.at(k * 20_000)), quat_to_matrix(q), atol=1e-12)


def test_frame_older_than_history_says_so():
    h = AttitudeHistory(history_us=100_000)
    for k in range(50):
        h.append(k * 10_000, euler_to_quat(0.0, 0.0, 0.01 * k))
    oldest, newest = h.span_us
    assert newest == 490_000 and oldest <= newest - 100_000
    assert len(h) <= 12  # pruned to the horizon
    with pytest.raises(AttitudeTooOldError, match="older than the attitude history"):
        h.at(oldest - 1)
    h.at(oldest)  # the edge itself is inside


def test_slightly_newer_frame_holds_the_newest_sample_then_errors():
    h = AttitudeHistory(max_extrapolation_us=30_000)
    h.append(0, euler_to_quat(0.0, 0.0, 0.0))
    h.append(10_000, euler_to_quat(0.2, 0.0, 0.0))
    np.testing.assert_allclose(h.at(40_000), euler_to_quat(0.2, 0.0, 0.0), atol=1e-12)
    with pytest.raises(AttitudeTooNewError):
        h.at(40_001)


def test_empty_history_and_bad_samples():
    h = AttitudeHistory()
    with pytest.raises(AttitudeUnavailableError):
        h.at(0)
    with pytest.raises(ValueError):
        h.append(0, (0.0, 0.0, 0.0, 0.0))
    assert h.append(5, (1.0, 0.0, 0.0, 0.0))
    assert not h.append(5, (0.0, 1.0, 0.0, 0.0))  # not newer: ignored
    assert not h.append(3, (0.0, 1.0, 0.0, 0.0))
    np.testing.assert_allclose(h.at(5), (1.0, 0.0, 0.0, 0.0))
