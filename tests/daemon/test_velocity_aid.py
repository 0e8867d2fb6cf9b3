"""The autopilot's velocity error, measured from the frames (companion.estimation)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimation.velocity_aid import VelocityAid, VelocityAidConfig, target_offset_ned

Z_STAR = 1.0
TARGET = np.array([0.3, -0.2, 0.0])  # the target's centroid, NED (m)


def _moments(position: np.ndarray, yaw: float) -> np.ndarray:
    """s of a vehicle at ``position`` (NED) and ``yaw``: the target's offset in V / z*."""
    d = TARGET - position
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([(c * d[0] + s * d[1]), (-s * d[0] + c * d[1]), d[2], 0.0]) / Z_STAR


def _fly(bias_of_t, velocity_of_t, yaw_of_t, seconds: float = 4.0, noise_px: float = 0.0):
    """A vehicle flying ``velocity_of_t`` (NED, truth), an autopilot reporting it plus
    ``bias_of_t`` at 50 Hz, frames at 10 Hz; returns (times, the aid's errors, the biases)."""
    aid = VelocityAid(VelocityAidConfig(), Z_STAR)
    rng = np.random.default_rng(0)
    dt_us = 20_000
    pos = np.array([0.0, 0.0, -2.5])
    samples: list[tuple[int, tuple[float, float, float]]] = []
    out_t, out_err, out_bias = [], [], []
    for k in range(int(seconds * 50) + 1):
        t_us = k * dt_us
        v = velocity_of_t(t_us / 1e6)
        if k:
            pos = pos + v * dt_us / 1e6
        samples.append((t_us, tuple(v + bias_of_t(t_us / 1e6))))
        if k % 5 == 0:
            s = _moments(pos, yaw_of_t(t_us / 1e6))
            s[:3] += rng.normal(0.0, noise_px / 500.0 * s[2], 3)  # f = 500 px
            aid.update(t_us, s, yaw_of_t(t_us / 1e6), samples)
            out_t.append(t_us / 1e6)
            out_err.append(aid.error.copy())
            out_bias.append(bias_of_t(t_us / 1e6))
    return np.array(out_t), np.array(out_err), np.array(out_bias)


def test_the_offset_is_the_target_from_the_vehicle_in_ned() -> None:
    pos, yaw = np.array([1.0, 2.0, -3.0]), 0.7
    np.testing.assert_allclose(
        target_offset_ned(_moments(pos, yaw), yaw, Z_STAR), TARGET - pos, atol=1e-12
    )


@pytest.mark.parametrize("yaw_rate", [0.0, 0.3])
def test_a_steady_error_is_measured_while_the_vehicle_moves(yaw_rate: float) -> None:
    bias = np.array([0.25, -0.15, 0.1])
    t, err, _ = _fly(
        lambda t: bias,
        lambda t: np.array([0.3 * math.sin(t), 0.2, -0.1 * math.cos(2 * t)]),
        lambda t: 0.2 + yaw_rate * t,
        noise_px=0.1,
    )
    assert np.all(err[t < 0.1] == 0.0)  # nothing before a window of frames
    np.testing.assert_allclose(err[t > 1.5], np.tile(bias, ((t > 1.5).sum(), 1)), atol=0.01)


def test_a_changing_error_is_followed_within_its_time_constant() -> None:
    # An error that steps by 0.3 m/s (an EKF correcting itself): followed without overshoot,
    # to within 0.05 m/s three time constants after the step's window has passed.
    cfg = VelocityAidConfig()

    def bias(t: float) -> np.ndarray:
        return np.array([0.0 if t < 2.0 else 0.3, 0.0, 0.0])

    t, err, _ = _fly(bias, lambda t: np.array([0.1, 0.0, 0.0]), lambda t: 0.0, seconds=10)
    after = t > 2.0 + cfg.window_s + 3 * cfg.tau_s
    np.testing.assert_allclose(err[after, 0], 0.3, atol=0.05)
    assert np.all(err[:, 0] <= 0.3 + 1e-9) and np.all(np.diff(err[t > 2.0, 0]) >= -1e-9)
    assert np.max(np.abs(err[:, 1:])) < 1e-6


def test_a_frame_that_does_not_fit_restarts_the_estimate() -> None:
    aid = VelocityAid(VelocityAidConfig(), Z_STAR)
    samples = [(k * 20_000, (0.0, 0.0, 0.0)) for k in range(100)]
    for k in range(0, 60, 5):
        aid.update(k * 20_000, _moments(np.array([0.0, 0.0, -2.0]), 0.0), 0.0, samples)
    assert aid.valid
    # A detection 1 m off in one frame: not an autopilot error of 3 m/s.
    aid.update(60 * 20_000, _moments(np.array([1.0, 0.0, -2.0]), 0.0), 0.0, samples)
    assert not aid.valid and np.all(aid.error == 0.0)


def test_disabled_it_reports_no_error() -> None:
    aid = VelocityAid(VelocityAidConfig(enabled=False), Z_STAR)
    samples = [(k * 20_000, (0.5, 0.0, 0.0)) for k in range(100)]
    for k in range(0, 100, 5):
        aid.update(k * 20_000, _moments(np.array([0.0, 0.0, -2.0]), 0.0), 0.0, samples)
    assert aid.valid and np.all(aid.error == 0.0)
