"""Quaternion helpers of the autopilot, in plain floats (q = (w, x, y, z), body FRD -> NED).

The autopilot has its own copy of these on purpose: the physics integrates its own kinematics,
so a sign error here shows up as a controller that does not track rather than being hidden.
"""

from __future__ import annotations

import math

Quat = tuple[float, float, float, float]


def qmul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a (x) b."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def qconj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def qnormalize(q: Quat) -> Quat | None:
    """Unit quaternion, or None if q is zero or not finite."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (n > 1e-6 and math.isfinite(n)):
        return None
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def yaw_of(q: Quat) -> float:
    """ZYX Euler yaw (rad) of a body -> NED quaternion."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def euler_of(q: Quat) -> tuple[float, float, float]:
    """ZYX Euler (roll, pitch, yaw) in rad, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(max(-1.0, min(1.0, s)))
    return roll, pitch, yaw_of(q)


def from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Quaternion of R = Rz(yaw) Ry(pitch) Rx(roll) (docs/model.md section 1)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def body_z(q: Quat) -> tuple[float, float, float]:
    """Body z axis (down) expressed in NED: the third column of R(q)."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def from_axes(
    bx: tuple[float, float, float], by: tuple[float, float, float], bz: tuple[float, float, float]
) -> Quat:
    """Quaternion of the rotation matrix with columns bx, by, bz (orthonormal, right-handed)."""
    r00, r10, r20 = bx
    r01, r11, r21 = by
    r02, r12, r22 = bz
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    if r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        return ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    if r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        return ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
    return ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)


def tilt_of(q: Quat) -> float:
    """Angle (rad) between body z and NED z."""
    _, x, y, _ = q
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))


def limit_tilt(q: Quat, tilt_max: float) -> Quat:
    """q with its tilt reduced to at most ``tilt_max`` (rad), keeping heading and tilt direction."""
    tilt = tilt_of(q)
    if tilt <= tilt_max:
        return q
    bz = body_z(q)
    h = math.hypot(bz[0], bz[1])
    if h < 1e-9:  # upside down: direction undefined, tilt toward north
        dx, dy = 1.0, 0.0
    else:
        dx, dy = bz[0] / h, bz[1] / h
    s, c = math.sin(tilt_max), math.cos(tilt_max)
    return attitude_from_body_z((s * dx, s * dy, c), yaw_of(q))


def attitude_from_body_z(bz: tuple[float, float, float], yaw: float) -> Quat:
    """Attitude whose body z is ``bz`` (unit, NED) and whose heading is ``yaw`` (PX4's
    bodyzToAttitude): body x is the heading direction projected onto the plane normal to bz."""
    zx, zy, zz = bz
    yc = (-math.sin(yaw), math.cos(yaw), 0.0)
    # body x = yc x bz
    xx = yc[1] * zz - yc[2] * zy
    xy = yc[2] * zx - yc[0] * zz
    xz = yc[0] * zy - yc[1] * zx
    if zz < 0.0:  # upside down thrust: keep a consistent x (PX4 flips it)
        xx, xy, xz = -xx, -xy, -xz
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    if n < 1e-9:
        xx, xy, xz = 1.0, 0.0, 0.0
    else:
        xx, xy, xz = xx / n, xy / n, xz / n
    # body y = bz x bx
    yx = zy * xz - zz * xy
    yy = zz * xx - zx * xz
    yz = zx * xy - zy * xx
    return from_axes((xx, xy, xz), (yx, yy, yz), (zx, zy, zz))
