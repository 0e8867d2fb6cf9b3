"""The state estimate the autopilot flies on and reports: truth plus seeded white noise.

Frames: q rotates body FRD -> NED, rates in body FRD (rad/s), position/velocity NED (m, m/s),
specific force in body FRD (m/s^2, what an accelerometer measures).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.config import SensorNoiseConfig
from sitl.vehicle.quadrotor import Quadrotor


@dataclass(frozen=True, slots=True)
class Estimate:
    q: tuple[float, float, float, float]  # (w, x, y, z), body FRD -> NED
    rates_frd: tuple[float, float, float]  # rad/s
    position_ned: tuple[float, float, float]  # m
    velocity_ned: tuple[float, float, float]  # m/s
    specific_force_frd: tuple[float, float, float]  # m/s^2


class Sensors:
    """Measures a :class:`Quadrotor`; noise standard deviations come from the profile.

    Attitude noise is a small rotation (rad, per body axis) applied to the true attitude, so
    the reported quaternion stays a unit quaternion.
    """

    def __init__(self, cfg: SensorNoiseConfig) -> None:
        self.cfg = cfg
        # Standard normals drawn in blocks: one numpy call per few hundred steps costs far
        # less than a Python-level Gaussian per sample in the 250 Hz loop.
        self._rng = np.random.default_rng(cfg.seed)
        self._block: list[float] = []
        self._next = 0
        self._noisy = (
            cfg.attitude_rad > 0.0
            or cfg.rate_rad_s > 0.0
            or cfg.velocity_m_s > 0.0
            or cfg.position_m > 0.0
        )

    def measure(self, vehicle: Quadrotor) -> Estimate:
        """The estimate of the vehicle's current truth state (noisy if the profile says so)."""
        if not self._noisy:
            return Estimate(
                vehicle.quaternion,
                vehicle.rates_frd,
                vehicle.position_ned,
                vehicle.velocity_ned,
                vehicle.specific_force_frd,
            )
        c = self.cfg
        # 12 normals per measurement, always consumed, so each stream is reproducible
        i = self._next
        if i + 12 > len(self._block):
            self._block = self._rng.standard_normal(4800).tolist()
            i = 0
        n = self._block
        self._next = i + 12
        q = vehicle.quaternion
        if c.attitude_rad > 0.0:
            s = c.attitude_rad
            q = _perturb(q, s * n[i], s * n[i + 1], s * n[i + 2])
        w = vehicle.rates_frd
        if c.rate_rad_s > 0.0:
            s = c.rate_rad_s
            w = (w[0] + s * n[i + 3], w[1] + s * n[i + 4], w[2] + s * n[i + 5])
        p = vehicle.position_ned
        if c.position_m > 0.0:
            s = c.position_m
            p = (p[0] + s * n[i + 6], p[1] + s * n[i + 7], p[2] + s * n[i + 8])
        v = vehicle.velocity_ned
        if c.velocity_m_s > 0.0:
            s = c.velocity_m_s
            v = (v[0] + s * n[i + 9], v[1] + s * n[i + 10], v[2] + s * n[i + 11])
        return Estimate(q, w, p, v, vehicle.specific_force_frd)


def _perturb(
    q: tuple[float, float, float, float], ex: float, ey: float, ez: float
) -> tuple[float, float, float, float]:
    """q (x) exp(e/2): the attitude rotated by the small body-frame rotation vector e (rad)."""
    a = math.sqrt(ex * ex + ey * ey + ez * ez)
    if a < 1e-12:
        return q
    s = math.sin(0.5 * a) / a
    dw, dx, dy, dz = math.cos(0.5 * a), ex * s, ey * s, ez * s
    w, x, y, z = q
    return (
        w * dw - x * dx - y * dy - z * dz,
        w * dx + x * dw + y * dz - z * dy,
        w * dy - x * dz + y * dw + z * dx,
        w * dz + x * dy - y * dx + z * dw,
    )
