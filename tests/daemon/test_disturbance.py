"""The disturbance observer (companion.estimation.disturbance)."""

from __future__ import annotations

import numpy as np

from companion.estimation.disturbance import DisturbanceConfig, DisturbanceObserver


def _run(d_true: np.ndarray, seconds: float, cfg: DisturbanceConfig, noise: float = 0.0):
    """A vehicle commanded h(t) at 10 Hz ticks in a constant disturbance: W' = h + d."""
    obs = DisturbanceObserver(cfg)
    rng = np.random.default_rng(1)
    w = np.zeros(3)
    t_us, dt = 0, 0.1
    out = []
    for k in range(int(seconds / dt)):
        h = np.array([0.5 * np.sin(0.7 * k * dt), -0.3, 0.2 * np.cos(k * dt)])
        obs.update(t_us, w + rng.normal(0.0, noise, 3))
        obs.commanded(h, dt)
        w = w + (h + d_true) * dt
        t_us += int(dt * 1e6)
        out.append(obs.estimate)
    return obs, np.array(out)


def test_a_constant_disturbance_is_found_within_its_time_constant() -> None:
    d = np.array([0.4, -0.25, 0.1])
    cfg = DisturbanceConfig(tau_s=1.0)
    obs, est = _run(d, 6.0, cfg, noise=0.01)
    np.testing.assert_allclose(est[-1], d, atol=0.05)
    # About 63 % of the way after one time constant (10 ticks of 0.1 s), not at once.
    assert 0.4 < est[10][0] / d[0] < 0.8
    assert obs.settled


def test_the_estimate_is_bounded_and_disabled_reports_none() -> None:
    d = np.array([3.0, 0.0, 0.0])
    _, est = _run(d, 6.0, DisturbanceConfig(tau_s=0.5, max_m_s2=1.0))
    assert np.all(np.abs(est) <= 1.0 + 1e-12) and est[-1][0] == 1.0
    obs, est = _run(d, 2.0, DisturbanceConfig(enabled=False))
    assert np.all(est == 0.0) and obs.settled


def test_ticks_across_a_gap_are_not_differenced() -> None:
    obs = DisturbanceObserver(DisturbanceConfig(gap_s=0.3))
    obs.update(0, np.zeros(3))
    obs.update(1_000_000, np.array([5.0, 0.0, 0.0]))  # 1 s later: a pause, not a disturbance
    assert np.all(obs.estimate == 0.0)
    assert not obs.settled  # not a second of estimates yet


def test_a_transient_moves_the_estimate_no_faster_than_its_rate_bound() -> None:
    # Half a second of W' - h = 2 m/s^2 (an inner loop lagging a bang-bang input): the low
    # pass alone would learn 0.45 m/s^2 of it and feed it back; the rate bound keeps 0.15.
    for rate, most in ((0.3, 0.15 + 1e-9), (100.0, 0.5)):
        obs = DisturbanceObserver(DisturbanceConfig(tau_s=2.0, max_rate_m_s3=rate))
        w = np.zeros(3)
        for k in range(6):
            obs.update(k * 100_000, w)
            obs.commanded(np.zeros(3), 0.1)
            w = w + np.array([2.0, 0.0, 0.0]) * 0.1
        assert obs.estimate[0] <= most and (rate < 1 or obs.estimate[0] > 0.4)
