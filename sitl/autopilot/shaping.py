"""ArduCopter's kinematic shaping of GUIDED velocity + acceleration targets (pure math + state).

What ArduCopter's position controller does with a SET_POSITION_TARGET_LOCAL_NED carrying a
velocity and an acceleration feed-forward, as its source reads (written anew here):

- the GUIDED target velocity is integrated forward by the target acceleration at every loop
  (``v_in += a_in dt``) until the next message overwrites both, so a message means "this
  velocity now, changing at this rate";
- a desired velocity ``v_des`` (with desired position and acceleration) follows the target
  through a square-root controller: ``a_des -> sqrt_ctrl(v_in - v_des) + a_in``, the correction
  limited to ``accel_max`` and the change of ``a_des`` to ``jerk_max`` (gain
  ``jerk_max / accel_max``, 1/s); ``v_des`` and the desired position integrate ``a_des``;
- the position and velocity loops then track (position desired, ``v_des``, ``a_des``).

A feed-forward that is not the derivative of the velocities sent is therefore flown as one:
``v_des`` settles ``a_in / (jerk_max / accel_max)`` ahead of the target. Simplification: the
horizontal correction is limited in magnitude only (ArduCopter keeps 1/sqrt(2) of it for the
cross-track direction), and the saturation flags that pause the integration are left out.

Frames and units: NED m, m/s, m/s^2; jerk m/s^3; time s. Horizontal (x, y) and vertical (z)
have their own limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]


def sqrt_controller(error: float, p: float, second_order_limit: float, dt: float) -> float:
    """Rate that closes ``error``: ``p error`` near zero, ``sqrt(2 lim (|e| - lim / 2p^2))``
    beyond ``lim / p^2``, never more than closes the error within ``dt`` (same units as
    ``error`` per second)."""
    if second_order_limit <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_order_limit * abs(error)), error)
    else:
        linear = second_order_limit / (p * p)
        if abs(error) > linear:
            rate = math.copysign(
                math.sqrt(2.0 * second_order_limit * (abs(error) - 0.5 * linear)), error
            )
        else:
            rate = error * p
    if dt > 0.0:
        cap = abs(error) / dt
        rate = max(-cap, min(cap, rate))
    return rate


@dataclass(frozen=True)
class ShapingLimits:
    """``accel_xy``/``accel_z`` (m/s^2, > 0) and ``jerk_xy``/``jerk_z`` (m/s^3, > 0)."""

    accel_xy: float
    accel_z: float
    jerk_xy: float
    jerk_z: float


class VelAccelShaper:
    """GUIDED's velocity + acceleration target and the desired trajectory shaped from it.

    ``reset(pos, vel)`` starts from the vehicle's state (desired acceleration zero, target
    velocity and acceleration zero: a stop); ``set_target(vel, acc)`` is one message;
    ``step(dt)`` advances one loop and returns the desired (position, velocity, acceleration).
    """

    def __init__(self, limits: ShapingLimits) -> None:
        self.limits = limits
        self.pos: list[float] = [0.0, 0.0, 0.0]
        self.vel: list[float] = [0.0, 0.0, 0.0]
        self.acc: list[float] = [0.0, 0.0, 0.0]
        self.v_in: list[float] = [0.0, 0.0, 0.0]
        self.a_in: list[float] = [0.0, 0.0, 0.0]

    def reset(self, pos: Vec3, vel: Vec3) -> None:
        self.pos = [float(c) for c in pos]
        self.vel = [float(c) for c in vel]
        self.acc = [0.0, 0.0, 0.0]
        self.v_in = [0.0, 0.0, 0.0]
        self.a_in = [0.0, 0.0, 0.0]

    def set_target(self, vel: Vec3, acc: Vec3) -> None:
        """A new target: velocity (m/s) now, changing at ``acc`` (m/s^2) until the next one."""
        self.v_in = [float(c) for c in vel]
        self.a_in = [float(c) for c in acc]

    @property
    def target_velocity(self) -> Vec3:
        """The target velocity as integrated so far (m/s, NED)."""
        return (self.v_in[0], self.v_in[1], self.v_in[2])

    def step(self, dt: float) -> tuple[Vec3, Vec3, Vec3]:
        """Advance ``dt`` s; the desired position (m), velocity (m/s), acceleration (m/s^2)."""
        if dt <= 0.0:
            return self._out()
        lim = self.limits
        for i in range(3):
            self.pos[i] += self.vel[i] * dt + 0.5 * self.acc[i] * dt * dt
            self.vel[i] += self.acc[i] * dt
        # horizontal: vector correction limited in magnitude, then jerk-limited as a vector
        kp = lim.jerk_xy / lim.accel_xy
        ex, ey = self.v_in[0] - self.vel[0], self.v_in[1] - self.vel[1]
        e = math.hypot(ex, ey)
        if e > 0.0:
            c = min(sqrt_controller(e, kp, lim.jerk_xy, dt), lim.accel_xy) / e
            cx, cy = ex * c, ey * c
        else:
            cx = cy = 0.0
        dx = cx + self.a_in[0] - self.acc[0]
        dy = cy + self.a_in[1] - self.acc[1]
        d = math.hypot(dx, dy)
        step_max = lim.jerk_xy * dt
        if d > step_max:
            dx, dy = dx * step_max / d, dy * step_max / d
        self.acc[0] += dx
        self.acc[1] += dy
        # vertical
        kpz = lim.jerk_z / lim.accel_z
        cz = sqrt_controller(self.v_in[2] - self.vel[2], kpz, lim.jerk_z, dt)
        cz = max(-lim.accel_z, min(lim.accel_z, cz))
        dz = cz + self.a_in[2] - self.acc[2]
        self.acc[2] += max(-lim.jerk_z * dt, min(lim.jerk_z * dt, dz))
        # the target itself runs on with its acceleration until the next message
        for i in range(3):
            self.v_in[i] += self.a_in[i] * dt
        return self._out()

    def _out(self) -> tuple[Vec3, Vec3, Vec3]:
        p, v, a = self.pos, self.vel, self.acc
        return (p[0], p[1], p[2]), (v[0], v[1], v[2]), (a[0], a[1], a[2])
