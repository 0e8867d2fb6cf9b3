"""Body-rate PID of PX4's multicopter: rate error (rad/s, FRD) -> normalized torque [-1, 1].

P and I act on the error, D on the measured rate only (no derivative kick on setpoint steps),
low-passed at MC_DTERM_CUTOFF. The integrator is bounded (MC_*R_INT_LIM) and frozen while the
output saturates.
"""

from __future__ import annotations

import math

INT_LIM = 0.3  # MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM
DTERM_CUTOFF_HZ = 30.0  # MC_DTERM_CUTOFF


class RateController:
    def __init__(
        self,
        p: tuple[float, float, float],
        i: tuple[float, float, float],
        d: tuple[float, float, float],
        dterm_cutoff_hz: float = DTERM_CUTOFF_HZ,
    ) -> None:
        self.p = tuple(float(v) for v in p)
        self.i = tuple(float(v) for v in i)
        self.d = tuple(float(v) for v in d)
        self._tc = 1.0 / (2.0 * math.pi * dterm_cutoff_hz)
        self.reset()

    def reset(self) -> None:
        self._int = (0.0, 0.0, 0.0)
        self._prev: tuple[float, float, float] | None = None
        self._dfilt = (0.0, 0.0, 0.0)

    def update(
        self,
        rate_sp: tuple[float, float, float],
        rate: tuple[float, float, float],
        dt: float,
        integrate: bool = True,
    ) -> tuple[float, float, float]:
        """Normalized torque (FRD) for a rate setpoint and measured rate (rad/s) over ``dt``."""
        sx, sy, sz = rate_sp
        wx, wy, wz = rate
        ex, ey, ez = sx - wx, sy - wy, sz - wz
        prev = self._prev
        self._prev = rate
        if prev is None or dt <= 0.0:
            ax = ay = az = 0.0
        else:
            # filtered angular acceleration for the D term
            a = dt / (dt + self._tc)
            fx, fy, fz = self._dfilt
            ax = fx + a * ((wx - prev[0]) / dt - fx)
            ay = fy + a * ((wy - prev[1]) / dt - fy)
            az = fz + a * ((wz - prev[2]) / dt - fz)
            self._dfilt = (ax, ay, az)
        px, py, pz = self.p
        dx, dy, dz = self.d
        ix, iy, iz = self._int
        ux = px * ex + ix - dx * ax
        uy = py * ey + iy - dy * ay
        uz = pz * ez + iz - dz * az
        if integrate and dt > 0.0:
            kx, ky, kz = self.i
            # freeze an axis whose output already saturates in the error's direction
            if not (ux >= 1.0 and ex > 0.0) and not (ux <= -1.0 and ex < 0.0):
                ix = min(INT_LIM, max(-INT_LIM, ix + kx * ex * dt))
            if not (uy >= 1.0 and ey > 0.0) and not (uy <= -1.0 and ey < 0.0):
                iy = min(INT_LIM, max(-INT_LIM, iy + ky * ey * dt))
            if not (uz >= 1.0 and ez > 0.0) and not (uz <= -1.0 and ez < 0.0):
                iz = min(INT_LIM, max(-INT_LIM, iz + kz * ez * dt))
            self._int = (ix, iy, iz)
        return (
            1.0 if ux > 1.0 else (-1.0 if ux < -1.0 else ux),
            1.0 if uy > 1.0 else (-1.0 if uy < -1.0 else uy),
            1.0 if uz > 1.0 else (-1.0 if uz < -1.0 else uz),
        )
