"""Seeded disturbances: an acceleration (m/s^2, NED) on the translational dynamics.

Every model answers :meth:`Disturbance.accel_ned` for a simulation time t (s). Random models
draw on their own fixed time grid, so the realisation depends on the seed and t only, never on
how often or at which physics rate the simulator asks.
"""

from __future__ import annotations

import math
import random
from typing import Protocol

from sitl.config import DisturbanceConfig

Vec3 = tuple[float, float, float]
_ZERO: Vec3 = (0.0, 0.0, 0.0)


class Disturbance(Protocol):
    def accel_ned(self, t: float) -> Vec3:
        """Disturbance acceleration (m/s^2, NED) at simulation time ``t`` (s)."""
        ...


class NoDisturbance:
    def accel_ned(self, t: float) -> Vec3:
        return _ZERO


class ConstantDisturbance:
    """A steady wind, as a constant acceleration (m/s^2, NED)."""

    def __init__(self, accel_ned: Vec3) -> None:
        self._a = tuple(float(c) for c in accel_ned)

    def accel_ned(self, t: float) -> Vec3:
        return self._a  # type: ignore[return-value]


def _uniform_in_ball(rng: random.Random, radius: float) -> Vec3:
    """A point uniform in the 2-norm ball of ``radius`` (rejection from the cube)."""
    while True:
        x, y, z = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1, 1)
        if x * x + y * y + z * z <= 1.0:
            return (radius * x, radius * y, radius * z)


class _GridProcess:
    """Values on a fixed grid t_k = k * step, generated lazily in order and cached."""

    def __init__(self, step_s: float) -> None:
        self._step = step_s
        self._values: list[Vec3] = []
        self._k = -1
        self._last: Vec3 = _ZERO

    def _next(self) -> Vec3:
        raise NotImplementedError

    def accel_ned(self, t: float) -> Vec3:
        k = int(t / self._step) if t > 0.0 else 0
        if k == self._k:
            return self._last
        while len(self._values) <= k:
            self._values.append(self._next())
        self._k = k
        self._last = self._values[k]
        return self._last


class PiecewiseConstantBall(_GridProcess):
    """Uniform in the ball |w| <= w_bar, redrawn every ``hold_s`` seconds."""

    def __init__(self, w_bar: float, hold_s: float, seed: int) -> None:
        super().__init__(hold_s)
        self._rng = random.Random(seed)
        self._w_bar = w_bar

    def _next(self) -> Vec3:
        return _uniform_in_ball(self._rng, self._w_bar)


class GaussMarkovBall(_GridProcess):
    """First-order Gauss-Markov per axis (time constant tau_s), projected into |w| <= w_bar.

    The stationary standard deviation per axis is w_bar / 2, so the projection is active only
    in the tails; the grid step is tau/20 (at most 20 ms).
    """

    def __init__(self, w_bar: float, tau_s: float, seed: int) -> None:
        step = min(tau_s / 20.0, 0.02)
        super().__init__(step)
        self._rng = random.Random(seed)
        self._w_bar = w_bar
        self._phi = math.exp(-step / tau_s)
        sigma = 0.5 * w_bar
        self._drive = sigma * math.sqrt(1.0 - self._phi * self._phi)
        self._state = tuple(self._rng.gauss(0.0, sigma) for _ in range(3))

    def _next(self) -> Vec3:
        phi, d, g = self._phi, self._drive, self._rng.gauss
        x, y, z = (phi * c + d * g(0.0, 1.0) for c in self._state)
        n = math.sqrt(x * x + y * y + z * z)
        if n > self._w_bar:
            s = self._w_bar / n
            x, y, z = x * s, y * s, z * s
        self._state = (x, y, z)
        return (x, y, z)


class Gust:
    """Sinusoidal gusts: ``amplitude * sin(2 pi t / period)`` per axis (m/s^2, NED).

    With a ``start_s``, one discrete "1 - cos" gust instead: the amplitude scaled by
    ``sin^2(pi (t - start) / duration)`` inside [start, start + duration], zero outside.
    """

    def __init__(
        self, amplitude: Vec3, period_s: float, start_s: float | None, duration_s: float
    ) -> None:
        self._amp = tuple(float(c) for c in amplitude)
        self._w = 2.0 * math.pi / period_s
        self._start = start_s
        self._duration = duration_s

    def accel_ned(self, t: float) -> Vec3:
        ax, ay, az = self._amp
        if self._start is None:
            s = math.sin(self._w * t)
        else:
            u = (t - self._start) / self._duration
            if u < 0.0 or u > 1.0:
                return _ZERO
            s = math.sin(math.pi * u) ** 2
        return (ax * s, ay * s, az * s)


def make_disturbance(cfg: DisturbanceConfig) -> Disturbance:
    """The disturbance model the profile names (seeded by ``cfg.seed``)."""
    if cfg.type == "none":
        return NoDisturbance()
    if cfg.type == "constant":
        return ConstantDisturbance(cfg.constant_m_s2)
    if cfg.type == "gust":
        return Gust(
            cfg.gust_amplitude_m_s2, cfg.gust_period_s, cfg.gust_start_s, cfg.gust_duration_s
        )
    if cfg.type == "bounded_random":
        if cfg.process == "gauss_markov":
            return GaussMarkovBall(cfg.w_bar, cfg.tau_s, cfg.seed)
        return PiecewiseConstantBall(cfg.w_bar, cfg.hold_s, cfg.seed)
    raise ValueError(f"unknown disturbance type {cfg.type!r}")
