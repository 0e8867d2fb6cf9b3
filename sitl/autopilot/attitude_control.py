"""Quaternion attitude P controller of PX4's multicopter (tilt first, yaw weighted).

Inputs and outputs: attitude q and setpoint q_sp rotate body FRD -> NED; the result is a body
rate setpoint (FRD, rad/s). The tilt error is corrected along the shortest path and the
heading only with weight ``yaw_weight``, so a large yaw error never costs thrust direction.
"""

from __future__ import annotations

import math

from sitl.autopilot.quat import Quat

YAW_WEIGHT = 0.4  # MC_YAW_WEIGHT


class AttitudeController:
    def __init__(
        self,
        gains: tuple[float, float, float],
        rate_max: tuple[float, float, float],
        yaw_weight: float = YAW_WEIGHT,
    ) -> None:
        self.yaw_w = min(max(yaw_weight, 0.0), 1.0)
        # The yaw weight scales the yaw error down; compensate so small errors see MC_YAW_P.
        kz = gains[2] / self.yaw_w if self.yaw_w > 1e-4 else gains[2]
        self.gains = (float(gains[0]), float(gains[1]), kz)
        self.rate_max = tuple(float(r) for r in rate_max)

    def update(self, q: Quat, q_sp: Quat, yaw_rate_ff: float) -> tuple[float, float, float]:
        """Body rate setpoint (rad/s, FRD) for attitude ``q``, setpoint ``q_sp`` and a yaw-rate
        feed-forward about NED z (rad/s)."""
        w, x, y, z = q
        dw, dx, dy, dz = q_sp
        # body z axes (NED) of the attitude and of the setpoint
        ezx, ezy, ezz = 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)
        fzx = 2.0 * (dx * dz + dw * dy)
        fzy = 2.0 * (dy * dz - dw * dx)
        fzz = 1.0 - 2.0 * (dx * dx + dy * dy)
        # shortest rotation (NED) taking the body z onto the setpoint's: (1 + e.f, e x f)
        rw = 1.0 + ezx * fzx + ezy * fzy + ezz * fzz
        rx = ezy * fzz - ezz * fzy
        ry = ezz * fzx - ezx * fzz
        rz = ezx * fzy - ezy * fzx
        n = math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
        if rw < 1e-6 or n < 1e-9:
            # tilt error of 180 deg: no unique shortest path, go for the full setpoint
            tw, tx, ty, tz = dw, dx, dy, dz
        else:
            rw, rx, ry, rz = rw / n, rx / n, ry / n, rz / n
            # tilt-corrected attitude t = r (x) q
            tw = rw * w - rx * x - ry * y - rz * z
            tx = rw * x + rx * w + ry * z - rz * y
            ty = rw * y - rx * z + ry * w + rz * x
            tz = rw * z + rx * y - ry * x + rz * w
            # remaining rotation m = t^-1 (x) q_sp, a rotation about body z
            mw = tw * dw + tx * dx + ty * dy + tz * dz
            mz = tw * dz - tx * dy + ty * dx - tz * dw
            if mw < 0.0:
                mw, mz = -mw, -mz
            mw = min(mw, 1.0)
            mz = max(-1.0, min(1.0, mz))
            # scale the yaw part by the yaw weight: t (x) (cos(yw a), 0, 0, sin(yw a))
            ang = self.yaw_w * math.atan2(mz, mw)
            cw, cz = math.cos(ang), math.sin(ang)
            tw, tx, ty, tz = (
                tw * cw - tz * cz,
                tx * cw + ty * cz,
                ty * cw - tx * cz,
                tz * cw + tw * cz,
            )
        # error quaternion e = q^-1 (x) t, on the short side
        ew = w * tw + x * tx + y * ty + z * tz
        ex = w * tx - x * tw - y * tz + z * ty
        ey = w * ty + x * tz - y * tw - z * tx
        ez = w * tz - x * ty + y * tx - z * tw
        if ew < 0.0:
            ex, ey, ez = -ex, -ey, -ez
        kx, ky, kz = self.gains
        # feed-forward: NED z yaw rate in body axes = R^T e3 * rate
        px = 2.0 * ex * kx + yaw_rate_ff * 2.0 * (x * z - w * y)
        py = 2.0 * ey * ky + yaw_rate_ff * 2.0 * (y * z + w * x)
        pz = 2.0 * ez * kz + yaw_rate_ff * (1.0 - 2.0 * (x * x + y * y))
        mx, my, mz_ = self.rate_max
        return (
            mx if px > mx else (-mx if px < -mx else px),
            my if py > my else (-my if py < -my else py),
            mz_ if pz > mz_ else (-mz_ if pz < -mz_ else pz),
        )
