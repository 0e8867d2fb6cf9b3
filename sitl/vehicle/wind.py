"""Wind as the air's velocity (m/s, NED): steady, Dryden turbulence, a 1-cosine gust, summed.

Every model answers :meth:`Wind.update` for a simulation time t (s) and the vehicle's position
(m, NED) and velocity (m/s, NED); the vehicle feels the result through its drag on v - wind
(:mod:`sitl.vehicle.quadrotor`). The disturbance accelerations of
:mod:`sitl.vehicle.disturbance` are a separate, older input and act besides.

Dryden turbulence (MIL-F-8785C, low-altitude form) is generated on its own fixed time grid
(``GRID_S``) by the exact discretisation of its shaping filters, so with a fixed airspeed
the realisation depends on the seed and t only, never on the physics rate. The filters are
written in the non-dimensional distance xi = (distance flown through the air) / L, where the
spectra have no speed in them: one grid step advances xi by V h / L, with V the airspeed, so
a changing airspeed changes the time scales without changing the variance.
docs/sitl-wind.md has the models, their parameters and units.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from sitl.config import WindConfig

Vec3 = tuple[float, float, float]
_ZERO: Vec3 = (0.0, 0.0, 0.0)
# Turbulence grid (s): far finer than the filters' time scales L / V (seconds for any V a
# small vehicle flies at) and cheap, one step per 2.5 physics steps at 250 Hz.
GRID_S = 0.01
# Standard normals are drawn this many grid steps at a time: one numpy call costs far less
# than five Python-level Gaussians per step.
_BLOCK = 256
_SQRT3 = math.sqrt(3.0)


class Wind(Protocol):
    def update(self, t: float, position_ned: Vec3, velocity_ned: Vec3) -> Vec3:
        """Air velocity (m/s, NED) at time ``t`` (s) where the vehicle is (m, m/s NED)."""
        ...


class NoWind:
    def update(self, t: float, position_ned: Vec3, velocity_ned: Vec3) -> Vec3:
        return _ZERO


class SteadyWind:
    """The same air velocity (m/s, NED) everywhere, always."""

    def __init__(self, velocity_ned: Vec3) -> None:
        self._w = (float(velocity_ned[0]), float(velocity_ned[1]), float(velocity_ned[2]))

    def update(self, t: float, position_ned: Vec3, velocity_ned: Vec3) -> Vec3:
        return self._w


class Airspeed:
    """The speed (m/s) that drives Dryden's spatial spectra and carries a gust past the vehicle.

    ``fixed_m_s``: that speed, always. None: the vehicle's speed through the steady wind
    ``mean_ned`` (m/s NED), at least ``min_m_s`` (Dryden's time scales L / V are unbounded at
    V = 0, where the turbulence a hovering vehicle feels still changes).
    """

    def __init__(self, fixed_m_s: float | None, min_m_s: float, mean_ned: Vec3) -> None:
        self.fixed = fixed_m_s
        self._min = min_m_s
        self._mean = mean_ned

    def of(self, velocity_ned: Vec3) -> float:
        if self.fixed is not None:
            return self.fixed
        mx, my, mz = self._mean
        vx, vy, vz = velocity_ned
        v = math.sqrt((vx - mx) ** 2 + (vy - my) ** 2 + (vz - mz) ** 2)
        return v if v > self._min else self._min


def _p_tail(x: float, m: int) -> float:
    """1 - e^-x sum_{j<=m} x^j / j!: the exact noise variances below, accurate as x -> 0."""
    if x > 1.0:  # no cancellation to fear
        term = total = 1.0
        for j in range(1, m + 1):
            term *= x / j
            total += term
        return 1.0 - math.exp(-x) * total
    # e^-x sum_{j>m} x^j / j!, whose terms fall at least as fast as x^j / j!
    term = 1.0
    for j in range(1, m + 2):
        term *= x / j
    total, j = 0.0, m + 1
    while term > 1e-17 * total:
        total += term
        j += 1
        term *= x / j
    return math.exp(-x) * total


class _Axes:
    """Turbulence axes in NED: u along the steady wind's horizontal direction (north without
    one), v 90 deg to its right, w down."""

    def __init__(self, mean_ned: Vec3) -> None:
        n = math.hypot(mean_ned[0], mean_ned[1])
        self.c, self.s = (mean_ned[0] / n, mean_ned[1] / n) if n > 0.0 else (1.0, 0.0)

    def to_ned(self, u: float, v: float, w: float) -> Vec3:
        return (self.c * u - self.s * v, self.s * u + self.c * v, w)


class DrydenTurbulence:
    """Dryden gusts: three independent Gauss-Markov processes with Dryden's spectra.

    In xi = distance / L: u has the spectrum of 1 / (1 + p), v and w that of
    (1 + sqrt(3) p) / (1 + p)^2 (the lateral and vertical Dryden forms; their
    autocorrelations are e^-xi and (1 - xi / 2) e^-xi), each scaled to its sigma.
    ``sigma_m_s`` = (sigma_u, sigma_v, sigma_w) in m/s, ``length_m`` = (L_u, L_v, L_w) in m.
    The state starts stationary; values hold between grid points t_k = k GRID_S. The steady
    wind ``mean_ned`` (m/s NED) sets the axes and is added (one object, not a sum of two).
    """

    def __init__(
        self,
        sigma_m_s: Vec3,
        length_m: Vec3,
        airspeed: Airspeed,
        mean_ned: Vec3,
        seed: int,
    ) -> None:
        self._sigma = tuple(float(c) for c in sigma_m_s)
        self._length = tuple(float(c) for c in length_m)
        self._airspeed = airspeed
        self._mean = mean_ned
        self._axes = _Axes(mean_ned)
        self._rng = np.random.default_rng(seed)
        # state (u, v1, v2, w1, w2); stationary start: u ~ N(0, 1), (z1, z2) ~ N(0, P) with
        # P = [[1/4, 1/4], [1/4, 1/2]] = L L^T, L = [[1/2, 0], [1/2, 1/2]]
        n0, n1, n2, n3, n4 = self._rng.standard_normal(5).tolist()
        self._x = (n0, 0.5 * n1, 0.5 * (n1 + n2), 0.5 * n3, 0.5 * (n3 + n4))
        self._normals: list[float] = []
        self._i = 0
        self._k = 0
        self._coeffs: dict[float, tuple[float, ...]] = {}
        self._value = self._output()

    def _output(self) -> Vec3:
        su, sv, sw = self._sigma
        u, v1, v2, w1, w2 = self._x
        c1, c2 = 1.0 - _SQRT3, _SQRT3
        x, y, z = self._axes.to_ned(su * u, sv * (c1 * v1 + c2 * v2), sw * (c1 * w1 + c2 * w2))
        mx, my, mz = self._mean
        return (mx + x, my + y, mz + z)

    def _discretise(self, speed: float) -> tuple[float, ...]:
        """The transitions and the Cholesky factors of the exact noise covariances of one grid
        step at ``speed`` (m/s), where xi advances by d = V h / L on each axis."""
        out: list[float] = []
        for i, length in enumerate(self._length):
            d = speed * GRID_S / length
            e = math.exp(-d)
            if i == 0:
                # x' = -x + sqrt(2) n: phi = e^-d, q = 1 - e^-2d
                out += (e, math.sqrt(-math.expm1(-2.0 * d)))
                continue
            # z' = A z + (0, 1) n, A = [[-1, 1], [0, -1]]: Phi = e^-d [[1, d], [0, 1]] and
            # Q = int_0^d e^-2s [[s^2, s], [s, 1]] ds
            x = 2.0 * d
            q11 = 0.25 * _p_tail(x, 2)
            q12 = 0.25 * _p_tail(x, 1)
            q22 = 0.5 * _p_tail(x, 0)
            l11 = math.sqrt(q11)
            l21 = q12 / l11 if l11 > 0.0 else 0.0
            out += (e, e * d, l11, l21, math.sqrt(max(q22 - l21 * l21, 0.0)))
        if len(self._coeffs) > 1000:  # a vehicle flying through a range of airspeeds
            self._coeffs.clear()
        c = self._coeffs[speed] = tuple(out)
        return c

    def update(self, t: float, position_ned: Vec3, velocity_ned: Vec3) -> Vec3:
        k = int(t / GRID_S) if t > 0.0 else 0
        if k == self._k:
            return self._value
        if k < self._k:
            raise ValueError(f"turbulence asked for t = {t} s, before its last grid point")
        speed = self._airspeed.of(velocity_ned)
        if self._airspeed.fixed is None:
            # in 1 cm/s steps, so that a hovering vehicle reuses a few sets of coefficients
            speed = int(speed * 100.0 + 0.5) / 100.0
        c = self._coeffs.get(speed) or self._discretise(speed)
        eu, qu, ev, dv, a1, a2, a3, ew, dw, b1, b2, b3 = c
        u, v1, v2, w1, w2 = self._x
        normals, i = self._normals, self._i
        for _ in range(k - self._k):
            if i == len(normals):
                normals = self._normals = self._rng.standard_normal(5 * _BLOCK).tolist()
                i = 0
            n0, n1, n2, n3, n4 = normals[i : i + 5]
            i += 5
            u = eu * u + qu * n0
            v1, v2 = ev * v1 + dv * v2 + a1 * n1, ev * v2 + a2 * n1 + a3 * n2
            w1, w2 = ew * w1 + dw * w2 + b1 * n3, ew * w2 + b2 * n3 + b3 * n4
        self._x = (u, v1, v2, w1, w2)
        self._i = i
        self._k = k
        self._value = self._output()
        return self._value


class OneMinusCosineGust:
    """One discrete gust: ``amplitude * (1 - cos(2 pi x)) / 2`` (m/s, NED) for x in [0, 1],
    zero outside; x is the fraction of ``duration_s`` elapsed since ``start_s``, or of
    ``length_m`` flown through the air (at ``airspeed``) since then."""

    def __init__(
        self,
        amplitude_ned: Vec3,
        start_s: float,
        duration_s: float | None,
        length_m: float | None,
        airspeed: Airspeed,
    ) -> None:
        self._amp = tuple(float(c) for c in amplitude_ned)
        self._start = start_s
        if duration_s is None and length_m is None:
            raise ValueError("a gust needs a duration or a length")
        if duration_s is None and airspeed.fixed is not None:
            assert length_m is not None
            duration_s = length_m / airspeed.fixed
        self._duration = duration_s
        self._length = length_m
        self._airspeed = airspeed
        self._flown = 0.0  # m through the air since start_s (length with a varying airspeed)
        self._t_last: float | None = None

    def _fraction(self, t: float, velocity_ned: Vec3) -> float:
        if self._duration is not None:
            return (t - self._start) / self._duration
        assert self._length is not None
        if t < self._start:
            self._t_last = None
            return -1.0
        if self._t_last is not None:
            self._flown += self._airspeed.of(velocity_ned) * (t - self._t_last)
        self._t_last = t
        return self._flown / self._length

    def update(self, t: float, position_ned: Vec3, velocity_ned: Vec3) -> Vec3:
        x = self._fraction(t, velocity_ned)
        if x < 0.0 or x > 1.0:
            return _ZERO
        s = 0.5 * (1.0 - math.cos(2.0 * math.pi * x))
        ax, ay, az = self._amp
        return (ax * s, ay * s, az * s)


class WindSum:
    """The sum of several winds (m/s, NED)."""

    def __init__(self, parts: Sequence[Wind]) -> None:
        self._parts = tuple(parts)

    def update(self, t: float, position_ned: Vec3, velocity_ned: Vec3) -> Vec3:
        x = y = z = 0.0
        for part in self._parts:
            a, b, c = part.update(t, position_ned, velocity_ned)
            x += a
            y += b
            z += c
        return (x, y, z)


def make_wind(cfg: WindConfig) -> Wind:
    """The wind the profile describes (seeded by ``cfg.seed``); NoWind for calm air."""
    mean = tuple(float(c) for c in cfg.steady_m_s)
    airspeed = Airspeed(cfg.airspeed_m_s, cfg.min_airspeed_m_s, mean)  # type: ignore[arg-type]
    parts: list[Wind] = []
    sigma = cfg.sigma_m_s
    if any(c > 0.0 for c in sigma):
        parts.append(
            DrydenTurbulence(
                sigma,
                cfg.turbulence_length_m,
                airspeed,
                mean,  # type: ignore[arg-type]
                cfg.seed,
            )
        )
    elif any(c != 0.0 for c in mean):
        parts.append(SteadyWind(mean))  # type: ignore[arg-type]
    if cfg.gust_start_s is not None and any(c != 0.0 for c in cfg.gust_amplitude_m_s):
        parts.append(
            OneMinusCosineGust(
                cfg.gust_amplitude_m_s,
                cfg.gust_start_s,
                cfg.gust_duration_s,
                cfg.gust_length_m,
                airspeed,
            )
        )
    if not parts:
        return NoWind()
    return parts[0] if len(parts) == 1 else WindSum(parts)
