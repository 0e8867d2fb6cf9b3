"""The disturbance the vehicle flies in, estimated from its velocity and the inputs it was given.

The NMPC's model is ``v' = h`` (in the coordinates where the inner loops' lags are settled,
``W' = h`` exactly). What moves the vehicle besides the commanded h is the disturbance
``d = W' - h``: wind, a hover thrust that is not the vehicle's, and an autopilot whose attitude
estimate is off (PX4 SIH's EKF2 flew 1-3 deg of tilt error: 0.2-0.5 m/s^2 that neither it nor
the NMPC saw). Without it the NMPC settles where its cost balances the disturbance: 0.06-0.25 m
off at 1 m in a light breeze, and near the desired pose the four discs leave the image with far
less than that. The observer integrates the innovation between ticks,

    d_k = d_{k-1} + (dt / tau) ((W_k - W_{k-1}) / dt - mean h over the interval - d_{k-1}),

a first-order low pass of ``W' - h`` with time constant ``tau`` (s), bounded per axis, reset at
each engagement. The servo sends ``h - d`` for the NMPC's ``h``, so that the vehicle moves as
the NMPC's model says (offset-free: at rest on the reference the NMPC asks h = 0 and the
vehicle gets -d), and the robust tightening's disturbance bound then bounds the estimate's
error, not the wind. In velocity output the autopilot's own velocity loop takes the wind out
(its integrator), and what the servo feeds the observer is the move its velocity target asks
for: the estimate is then that loop's shortfall, which the feed-forward makes up.

Frames: NED (the disturbance of a steady wind is constant there, not in V), m/s and m/s^2;
times us of the autopilot's clock.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from companion.schema import non_negative, positive


@dataclass(frozen=True)
class DisturbanceConfig:
    """Profile section ``servo.disturbance``.

    ``enabled``: estimate it and send ``h - d``; ``tau_s``: the estimate's time constant (s;
    longer is smoother and leaves the inner loops' transients alone, shorter follows gusts:
    the velocity's noise becomes ``noise / tau`` of acceleration); ``max_m_s2``: its bound per
    axis (m/s^2; what remains of the input bound is the NMPC's to use); ``gap_s``: ticks
    further apart than this (s) are not differenced (the estimate holds); ``settle_s``,
    ``settle_m_s2``: the estimate is settled when it moved less than ``settle_m_s2`` (m/s^2,
    any axis) over the last ``settle_s`` (s): a vehicle is not converged before.
    ``max_rate_m_s3``: the fastest the estimate moves (m/s^2 per s, each axis): wind and a
    wrong hover thrust change slowly, while what moves W' - h faster (the inner loops'
    transients under a bang-bang input, an autopilot estimate's transients after an
    acceleration) is not a disturbance, and learnt as one it is fed back through h - d.
    """

    enabled: bool = True
    tau_s: float = field(default=2.0, metadata=positive())
    max_m_s2: float = field(default=1.0, metadata=non_negative())
    gap_s: float = field(default=0.3, metadata=positive())
    settle_s: float = field(default=1.0, metadata=positive())
    settle_m_s2: float = field(default=0.05, metadata=positive())
    max_rate_m_s3: float = field(default=0.3, metadata=positive())


class DisturbanceObserver:
    """The low-passed ``W' - h`` (m/s^2, NED) of the servo's ticks."""

    def __init__(self, cfg: DisturbanceConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        """No disturbance known (a new engagement)."""
        self._d = np.zeros(3)
        self._last: tuple[int, np.ndarray] | None = None
        self._history: deque[tuple[int, np.ndarray]] = deque()  # (t us, d) of settle_s
        self._h_integral = np.zeros(3)  # m/s: the commanded h integrated since the last tick

    def seed(self, d_ned: np.ndarray) -> None:
        """Start from ``d_ned`` (m/s^2, NED, bounded as every estimate): what the vehicle's
        attitude already carries when an engagement begins."""
        lim = self.cfg.max_m_s2
        self._d = np.clip(np.asarray(d_ned, dtype=float).reshape(3), -lim, lim)

    def restart(self) -> None:
        """Keep the estimate, forget the last tick: the vehicle was flown meanwhile by inputs
        the observer was not told of (the autopilot's hold)."""
        self._last = None
        self._h_integral = np.zeros(3)

    @property
    def estimate(self) -> np.ndarray:
        """(3,) m/s^2, NED (zero when disabled)."""
        return self._d.copy() if self.cfg.enabled else np.zeros(3)

    def commanded(self, h_ned: np.ndarray, dt_s: float) -> None:
        """The vehicle was commanded ``h_ned`` (m/s^2, NED, the acceleration sent: the NMPC's
        less the estimate) for ``dt_s`` seconds since the last call."""
        if dt_s > 0:
            self._h_integral += np.asarray(h_ned, dtype=float) * dt_s

    def update(self, t_us: int, w_ned: np.ndarray) -> None:
        """A tick at ``t_us`` with the settled velocity ``w_ned`` (m/s, NED)."""
        w = np.asarray(w_ned, dtype=float)
        last = self._last
        self._last = (t_us, w)
        h_integral, self._h_integral = self._h_integral, np.zeros(3)
        if last is None:
            return
        dt_s = (t_us - last[0]) / 1e6
        if not 0 < dt_s <= self.cfg.gap_s:
            return
        measured = (w - last[1] - h_integral) / dt_s
        a = 1.0 - math.exp(-dt_s / self.cfg.tau_s)
        lim = self.cfg.max_m_s2
        step = np.clip(
            a * (measured - self._d), -self.cfg.max_rate_m_s3 * dt_s, self.cfg.max_rate_m_s3 * dt_s
        )
        self._d = np.clip(self._d + step, -lim, lim)
        self._history.append((t_us, self._d))
        while t_us - self._history[0][0] > self.cfg.settle_s * 1e6:
            self._history.popleft()

    @property
    def settled(self) -> bool:
        """The estimate moved less than ``settle_m_s2`` over the last ``settle_s`` (always,
        when disabled)."""
        if not self.cfg.enabled:
            return True
        h = self._history
        if not h or (h[-1][0] - h[0][0]) < 0.8 * self.cfg.settle_s * 1e6:
            return False
        values = np.array([d for _, d in h])
        return bool(np.all(values.max(axis=0) - values.min(axis=0) <= self.cfg.settle_m_s2))
