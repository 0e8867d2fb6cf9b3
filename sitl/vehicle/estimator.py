"""The autopilot's state estimator, as a model of its errors: truth in, estimate out.

A real autopilot flies on and reports an EKF's estimate, not the truth. This model adds to the
white-noise :class:`~sitl.vehicle.sensors.Sensors` measurement the slow errors such an
estimator shows (sitl.config.EstimatorErrors gives their magnitudes and time constants):

- horizontal position: GPS-like wander (first-order Gauss-Markov per axis);
- velocity: a smooth wandering bias (second-order Gauss-Markov) plus a transient driven by
  the true acceleration, ``e' = -e / tau + gain * a``, that decays once it stops;
- heading: grows with the angle yawed (random sign per manoeuvre), decays slowly;
- roll and pitch: small smooth Gauss-Markov errors about the heading frame's axes;
- altitude: a baro offset that starts at a value at boot and settles exponentially.

Like EKF2's, the estimate is not one kinematic whole: its velocity does not integrate to its
position. The attitude quaternion carries the heading and tilt errors, so every message built
from it agrees. Rates and specific force stay the sensors' (gyro and accelerometer).

Frames: q rotates body FRD -> NED; position, velocity NED (m, m/s); heading and tilt (rad).
"""

from __future__ import annotations

import math
import random

from sitl.config import EstimatorErrors
from sitl.vehicle.quadrotor import Quadrotor
from sitl.vehicle.sensors import Estimate, Sensors

Quat = tuple[float, float, float, float]


class GaussMarkov:
    """Gauss-Markov process sampled every ``dt`` s, of stationary std ``sigma`` and time
    constant ``tau_s``; it starts drawn from its stationary distribution.

    ``order`` 1: x' = -x / tau + white noise, a random walk at short time scales (GPS-like).
    ``order`` 2: that process low-passed once more with the same tau, which makes it smooth
    (an estimator's slowly wandering bias has no steps); autocorrelation
    sigma^2 (1 + |s| / tau) exp(-|s| / tau).
    """

    __slots__ = ("_drive", "_inner", "_phi", "value")

    def __init__(
        self, sigma: float, tau_s: float, dt: float, rng: random.Random, order: int = 1
    ) -> None:
        self._phi = math.exp(-dt / tau_s)
        # Low-passing a first-order process with its own tau halves its variance.
        s1 = sigma * math.sqrt(2.0) if order == 2 else sigma
        self._drive = s1 * math.sqrt(1.0 - self._phi * self._phi)
        self._inner: float | None = None
        if order == 2:
            # The stationary joint law: inner ~ N(0, 2 sigma^2), value | inner ~ mean
            # inner / 2 (their covariance is sigma^2), conditional variance sigma^2 / 2.
            self._inner = s1 * rng.gauss(0.0, 1.0)
            self.value = 0.5 * self._inner + sigma * math.sqrt(0.5) * rng.gauss(0.0, 1.0)
        else:
            self.value = sigma * rng.gauss(0.0, 1.0)

    @property
    def active(self) -> bool:
        return self._drive > 0.0

    def step(self, normal: float) -> float:
        """Advance one sample with the standard normal ``normal``; the new value."""
        if self._inner is None:
            self.value = self._phi * self.value + self._drive * normal
        else:
            self._inner = self._phi * self._inner + self._drive * normal
            self.value = self._phi * self.value + (1.0 - self._phi) * self._inner
        return self.value


# The slow errors (Gauss-Markov, heading, baro, the attitude error they make) are updated
# every this many physics steps: their time constants are seconds, and at 250 Hz they cost
# half a physics step. The velocity transient follows every step's velocity change.
SLOW_EVERY = 5


class Estimator:
    """The estimate the autopilot flies on, one :meth:`update` per physics step of ``dt`` s.

    ``errors`` None: the sensors' measurement unchanged (truth plus white noise only).
    Seeded: the same seed, errors and truth give the same estimate.
    """

    def __init__(
        self, sensors: Sensors, errors: EstimatorErrors | None, seed: int, dt: float
    ) -> None:
        self.sensors = sensors
        self.errors = errors
        self._dt = dt
        rng = random.Random(seed)
        self._rng = rng
        e = errors or EstimatorErrors()
        slow = SLOW_EVERY * dt
        self._pos = [GaussMarkov(e.position_sigma_m, e.position_tau_s, slow, rng) for _ in range(2)]
        vs = (e.velocity_bias_sigma_m_s,) * 2 + (e.velocity_bias_vertical_sigma_m_s,)
        self._vbias = [GaussMarkov(s, e.velocity_bias_tau_s, slow, rng, 2) for s in vs]
        self._tilt = [GaussMarkov(e.tilt_sigma_rad, e.tilt_tau_s, slow, rng, 2) for _ in range(2)]
        self._gm = [g for g in (*self._pos, *self._vbias, *self._tilt) if g.active]
        self._ticks = 0
        self._tr_phi = math.exp(-dt / e.velocity_transient_tau_s)
        self._tr_gain = e.velocity_transient_gain
        self.transient = [0.0, 0.0, 0.0]
        self._hd_phi = math.exp(-slow / e.heading_tau_s)
        self._hd_gain = e.heading_gain
        self._hd_on = e.heading_manoeuvre_rate_rad_s * slow  # |yaw change| starting a manoeuvre
        self.heading = 0.0
        self._sign = 1.0
        self._manoeuvre = False
        self._baro0 = e.baro_offset_m
        self._baro_tau = e.baro_tau_s
        self._v_prev: tuple[float, float, float] | None = None
        self._yaw_prev: float | None = None
        # what the slow update leaves for every step: position offset (NED m), velocity bias
        # (NED m/s) and the attitude error as a quaternion applied on the NED side
        self._dp = (0.0, 0.0, 0.0)
        self._dv = (0.0, 0.0, 0.0)
        self._qe = (1.0, 0.0, 0.0, 0.0)

    @property
    def enabled(self) -> bool:
        return self.errors is not None

    def baro_offset(self, t: float) -> float:
        """How far (m) the estimate's altitude is above the truth at time ``t`` (s since boot)."""
        return self._baro0 * math.exp(-t / self._baro_tau)

    def update(self, t: float, vehicle: Quadrotor) -> Estimate:
        """The estimate of the vehicle's truth now (``t``: s since boot, one step after the
        last call)."""
        meas = self.sensors.measure(vehicle)
        if self.errors is None:
            return meas
        if self._ticks % SLOW_EVERY == 0:
            self._slow_update(t, vehicle.quaternion)
        self._ticks += 1
        v = vehicle.velocity_ned
        tr = self.transient
        vp = self._v_prev
        if vp is not None:
            k, phi = self._tr_gain, self._tr_phi
            tr[0] = phi * tr[0] + k * (v[0] - vp[0])
            tr[1] = phi * tr[1] + k * (v[1] - vp[1])
            tr[2] = phi * tr[2] + k * (v[2] - vp[2])
        self._v_prev = v
        px, py, pz = meas.position_ned
        dp, dv = self._dp, self._dv
        mv = meas.velocity_ned
        # exp(e/2) (x) q: the attitude rotated by the NED rotation vector of the errors
        dw, dx, dy, dz = self._qe
        w, x, y, z = meas.q
        q = (
            dw * w - dx * x - dy * y - dz * z,
            dw * x + dx * w + dy * z - dz * y,
            dw * y - dx * z + dy * w + dz * x,
            dw * z + dx * y - dy * x + dz * w,
        )
        return Estimate(
            q,
            meas.rates_frd,
            (px + dp[0], py + dp[1], pz + dp[2]),
            (mv[0] + dv[0] + tr[0], mv[1] + dv[1] + tr[1], mv[2] + dv[2] + tr[2]),
            meas.specific_force_frd,
        )

    def _slow_update(self, t: float, q_true: Quat) -> None:
        rng = self._rng
        if self._ticks:
            for g in self._gm:
                g.step(rng.gauss(0.0, 1.0))
        w, x, y, z = q_true
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        if self._yaw_prev is not None:
            turned = abs(math.remainder(yaw - self._yaw_prev, math.tau))
            if turned > self._hd_on:
                if not self._manoeuvre:
                    self._manoeuvre = True
                    self._sign = 1.0 if rng.random() < 0.5 else -1.0
            elif turned < 0.5 * self._hd_on:
                self._manoeuvre = False
            self.heading = self._hd_phi * self.heading + self._sign * self._hd_gain * turned
        self._yaw_prev = yaw
        self._dp = (self._pos[0].value, self._pos[1].value, -self.baro_offset(t))
        b = self._vbias
        self._dv = (b[0].value, b[1].value, b[2].value)
        # Tilt errors about the heading frame's forward and right axes, in NED.
        c, s = math.cos(yaw), math.sin(yaw)
        er, ep = self._tilt[0].value, self._tilt[1].value
        self._qe = _rotation(c * er - s * ep, s * er + c * ep, self.heading)


def _rotation(ex: float, ey: float, ez: float) -> Quat:
    """exp(e/2): the unit quaternion of the rotation vector e (rad)."""
    a = math.sqrt(ex * ex + ey * ey + ez * ez)
    if a < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    h = math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), ex * h, ey * h, ez * h)
