"""PX4-like position and velocity control: setpoints (NED) -> thrust vector -> attitude.

Position P gives a velocity setpoint (plus feed-forward), clamped to MPC_XY_VEL_MAX and
MPC_Z_VEL_MAX_UP/DN; velocity PID gives an acceleration setpoint (plus feed-forward); the
acceleration becomes the specific force F = g e3 - a the rotors must produce, limited in tilt
and thrust, and finally an attitude (body z along F) and a normalized collective thrust
(hover_throttle * |F| / g, the same linear thrust model as the companion's).

Per axis, NaN means "not controlled": a NaN position leaves the velocity feed-forward alone, a
NaN velocity (with no position) means acceleration-only control on that axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.autopilot.quat import Quat, attitude_from_body_z

G = 9.8
NAN = float("nan")
INT_LIM_XY = 3.0  # m/s^2, bound of the horizontal velocity integrator
INT_LIM_Z = 6.0  # m/s^2
ACC_LPF_HZ = 5.0  # velocity derivative filter of the D term


@dataclass(frozen=True, slots=True)
class Limits:
    """Velocity limits (m/s, >= 0): horizontal norm, up (climb) and down (descent)."""

    xy: float
    up: float
    down: float


class PositionController:
    def __init__(
        self,
        pos_p: tuple[float, float, float],
        vel_p: tuple[float, float, float],
        vel_i: tuple[float, float, float],
        vel_d: tuple[float, float, float],
        hover_throttle: float,
        thrust_min: float,
        thrust_max: float,
        tilt_max_rad: float,
    ) -> None:
        self.pos_p = pos_p
        self.vel_p = vel_p
        self.vel_i = vel_i
        self.vel_d = vel_d
        self.hover = hover_throttle
        self.f_min = thrust_min * G / hover_throttle  # m/s^2 of specific force
        self.f_max = thrust_max * G / hover_throttle
        self.tan_tilt = math.tan(min(tilt_max_rad, 1.5))
        self.reset()

    def reset(self) -> None:
        self._int = [0.0, 0.0, 0.0]
        self._prev_v: tuple[float, float, float] | None = None
        self._acc = [0.0, 0.0, 0.0]
        self.vel_sp: tuple[float, float, float] = (NAN, NAN, NAN)
        self.acc_sp: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def preload(self, acc_ned: tuple[float, float, float]) -> None:
        """The velocity loop's integrator holding ``acc_ned`` (m/s^2, NED) at rest, within its
        bounds: a hover that has been holding a steady push for a while."""
        for i, lim in enumerate((INT_LIM_XY, INT_LIM_XY, INT_LIM_Z)):
            self._int[i] = max(-lim, min(lim, float(acc_ned[i])))

    def update(
        self,
        dt: float,
        pos: tuple[float, float, float],
        vel: tuple[float, float, float],
        pos_sp: tuple[float, float, float],
        vel_ff: tuple[float, float, float],
        acc_ff: tuple[float, float, float],
        yaw_sp: float,
        limits: Limits,
    ) -> tuple[Quat, float]:
        """Attitude setpoint (body FRD -> NED) and normalized thrust for the given setpoints.

        ``pos``/``vel``: estimate (NED m, m/s); ``pos_sp``, ``vel_ff``, ``acc_ff``: setpoints
        (NED m, m/s, m/s^2; NaN per axis where not given); ``yaw_sp`` rad.
        """
        # velocity derivative (for the D term), low-passed
        if self._prev_v is not None and dt > 0.0:
            a = dt / (dt + 1.0 / (2.0 * math.pi * ACC_LPF_HZ))
            for i in range(3):
                self._acc[i] += a * ((vel[i] - self._prev_v[i]) / dt - self._acc[i])
        self._prev_v = vel

        vsp = [NAN, NAN, NAN]
        for i in range(3):
            ff = vel_ff[i]
            if pos_sp[i] == pos_sp[i]:
                vsp[i] = self.pos_p[i] * (pos_sp[i] - pos[i]) + (ff if ff == ff else 0.0)
            elif ff == ff:
                vsp[i] = ff
        # velocity limits: horizontal norm, then vertical (NED z down: up is negative)
        if vsp[0] == vsp[0] and vsp[1] == vsp[1]:
            h = math.hypot(vsp[0], vsp[1])
            if h > limits.xy:
                s = limits.xy / h
                vsp[0] *= s
                vsp[1] *= s
        else:
            for i in (0, 1):
                if vsp[i] == vsp[i]:
                    vsp[i] = max(-limits.xy, min(limits.xy, vsp[i]))
        if vsp[2] == vsp[2]:
            vsp[2] = max(-limits.up, min(limits.down, vsp[2]))

        acc = [0.0, 0.0, 0.0]
        for i in range(3):
            ff = acc_ff[i]
            acc[i] = ff if ff == ff else 0.0
            if vsp[i] == vsp[i]:
                acc[i] += (
                    self.vel_p[i] * (vsp[i] - vel[i]) + self._int[i] - self.vel_d[i] * self._acc[i]
                )

        # specific force the rotors must produce: F = g e3 - a (NED), thrust along -body z
        fz = G - acc[2]
        fz_sat = fz < self.f_min or fz > self.f_max
        fz = min(self.f_max, max(self.f_min, fz))
        fx, fy = -acc[0], -acc[1]
        fh = math.hypot(fx, fy)
        fh_max = min(fz * self.tan_tilt, math.sqrt(max(self.f_max * self.f_max - fz * fz, 0.0)))
        fh_sat = fh > fh_max
        if fh_sat:
            s = fh_max / fh
            fx, fy = fx * s, fy * s

        # Anti-windup as PX4: vertically, stop integrating into thrust saturation;
        # horizontally, back-calculate the error the saturated acceleration corresponds to.
        for i in range(3):
            if vsp[i] != vsp[i]:
                continue
            e = vsp[i] - vel[i]
            if i == 2 and fz_sat and (e * (G - acc[2] - fz)) < 0.0:
                continue
            if i < 2 and fh_sat and self.vel_p[i] > 0.0:
                produced = -fx if i == 0 else -fy
                e -= (acc[i] - produced) * 2.0 / self.vel_p[i]
            lim = INT_LIM_Z if i == 2 else INT_LIM_XY
            self._int[i] = max(-lim, min(lim, self._int[i] + self.vel_i[i] * e * dt))

        self.vel_sp = (vsp[0], vsp[1], vsp[2])
        self.acc_sp = (-fx, -fy, G - fz)
        f = math.sqrt(fx * fx + fy * fy + fz * fz)
        q_sp = attitude_from_body_z((fx / f, fy / f, fz / f), yaw_sp)
        return q_sp, self.hover * f / G
