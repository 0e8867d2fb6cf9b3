"""Offboard setpoints as PX4's MAVLink receiver reads them: type_mask, frames, validation.

Pure functions from the decoded MAVLink fields to a validated, clamped setpoint, or None when
PX4 would reject the message: NaN or infinity in any field the mask says is used, a zero
quaternion, a mask that leaves nothing to control, a force setpoint, an unknown frame.

Frames: results are NED (m, m/s, m/s^2), quaternions rotate body FRD -> NED, body rates FRD
(rad/s), yaw absolute about NED z (rad), as PX4 reads it in every frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.autopilot.quat import Quat, limit_tilt, qnormalize

NAN = float("nan")
Vec3 = tuple[float, float, float]

# SET_ATTITUDE_TARGET type_mask
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_IGNORE_THRUST = 64
ATT_IGNORE_ATTITUDE = 128

# SET_POSITION_TARGET_LOCAL_NED type_mask
POS_IGNORE = (1, 2, 4)
VEL_IGNORE = (8, 16, 32)
ACC_IGNORE = (64, 128, 256)
FORCE_SETPOINT = 512
YAW_IGNORE = 1024
YAW_RATE_IGNORE = 2048

# MAV_FRAME
FRAME_LOCAL_NED = 1
FRAME_LOCAL_OFFSET_NED = 7
FRAME_BODY_NED = 8
FRAME_BODY_OFFSET_NED = 9
FRAME_BODY_FRD = 12
_BODY_FRAMES = (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED, FRAME_BODY_FRD)
_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, *_BODY_FRAMES)


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """A validated SET_ATTITUDE_TARGET.

    ``q`` (body FRD -> NED, tilt-limited) or None for pure body-rate control; ``rates`` body
    rate setpoint (FRD rad/s, clamped, 0 where ignored) used when q is None; ``yaw_rate_ff``
    yaw-rate feed-forward about NED z (rad/s) used with q; ``thrust`` normalized collective
    thrust, clamped, or None when the message ignores it.
    """

    q: Quat | None
    rates: Vec3
    yaw_rate_ff: float
    thrust: float | None


@dataclass(frozen=True, slots=True)
class LocalSetpoint:
    """A validated SET_POSITION_TARGET_LOCAL_NED in the local NED frame, NaN where unused:
    position (m), velocity (m/s), acceleration feed-forward (m/s^2), yaw (rad), yaw rate
    (rad/s, clamped)."""

    pos: Vec3
    vel: Vec3
    acc: Vec3
    yaw: float
    yaw_rate: float


def _finite(v: float) -> bool:
    return isinstance(v, int | float) and math.isfinite(v)


def decode_attitude_target(
    type_mask: int,
    q: tuple[float, float, float, float],
    body_rates: Vec3,
    thrust: float,
    thrust_range: tuple[float, float],
    rate_max: Vec3,
    tilt_max_rad: float,
) -> AttitudeSetpoint | None:
    """SET_ATTITUDE_TARGET fields -> setpoint, or None if PX4 would reject it."""
    q, body_rates = tuple(q), tuple(body_rates)
    if len(q) != 4 or len(body_rates) != 3:
        return None
    ignore_att = bool(type_mask & ATT_IGNORE_ATTITUDE)
    ignore_thrust = bool(type_mask & ATT_IGNORE_THRUST)
    ign = (
        bool(type_mask & ATT_IGNORE_ROLL_RATE),
        bool(type_mask & ATT_IGNORE_PITCH_RATE),
        bool(type_mask & ATT_IGNORE_YAW_RATE),
    )
    if ignore_att and all(ign):
        return None  # neither attitude nor a rate: nothing to fly
    if not ignore_thrust and not _finite(thrust):
        return None
    if any(not i and not _finite(r) for i, r in zip(ign, body_rates, strict=True)):
        return None
    thr = None
    if not ignore_thrust:
        lo, hi = thrust_range
        thr = min(hi, max(lo, float(thrust)))
    if ignore_att:
        rates = tuple(
            0.0 if i else max(-m, min(m, float(r)))
            for i, r, m in zip(ign, body_rates, rate_max, strict=True)
        )
        return AttitudeSetpoint(None, rates, 0.0, thr)  # type: ignore[arg-type]
    if not all(_finite(c) for c in q):
        return None
    qn = qnormalize(tuple(float(c) for c in q))  # type: ignore[arg-type]
    if qn is None:
        return None
    yr = 0.0 if ign[2] else max(-rate_max[2], min(rate_max[2], float(body_rates[2])))
    return AttitudeSetpoint(limit_tilt(qn, tilt_max_rad), (0.0, 0.0, 0.0), yr, thr)


def decode_local_ned(
    frame: int,
    type_mask: int,
    pos: Vec3,
    vel: Vec3,
    acc: Vec3,
    yaw: float,
    yaw_rate: float,
    position_ned: Vec3 | None,
    heading_rad: float,
    yaw_rate_max: float,
) -> LocalSetpoint | None:
    """SET_POSITION_TARGET_LOCAL_NED fields -> local NED setpoint, or None if rejected.

    ``position_ned``/``heading_rad``: the vehicle's current estimate, for the offset and body
    frames (None: not known yet, so only LOCAL_NED is accepted). Offset and body frames give
    the position relative to the vehicle; body frames rotate x/y by the heading.
    """
    if frame not in _FRAMES:
        return None
    pos, vel, acc = tuple(pos), tuple(vel), tuple(acc)
    if not len(pos) == len(vel) == len(acc) == 3:
        return None
    use_p = tuple(not type_mask & b for b in POS_IGNORE)
    use_v = tuple(not type_mask & b for b in VEL_IGNORE)
    use_a = tuple(not type_mask & b for b in ACC_IGNORE)
    use_yaw = not type_mask & YAW_IGNORE
    use_yr = not type_mask & YAW_RATE_IGNORE
    if (type_mask & FORCE_SETPOINT) and any(use_a):
        return None  # force setpoints are not supported (PX4 neither)
    for used, vec in ((use_p, pos), (use_v, vel), (use_a, acc)):
        if any(u and not _finite(c) for u, c in zip(used, vec, strict=True)):
            return None
    if (use_yaw and not _finite(yaw)) or (use_yr and not _finite(yaw_rate)):
        return None
    if not all(use_p[i] or use_v[i] or use_a[i] for i in range(3)):
        return None  # an axis with nothing to control
    p = [float(c) if u else NAN for u, c in zip(use_p, pos, strict=True)]
    v = [float(c) if u else NAN for u, c in zip(use_v, vel, strict=True)]
    a = [float(c) if u else NAN for u, c in zip(use_a, acc, strict=True)]
    if frame != FRAME_LOCAL_NED:
        if position_ned is None:
            return None
        if frame in _BODY_FRAMES:
            if any(u[0] != u[1] for u in (use_p, use_v, use_a)):
                return None  # half a horizontal vector cannot be rotated
            c, s = math.cos(heading_rad), math.sin(heading_rad)
            for used, vec in ((use_p, p), (use_v, v), (use_a, a)):
                if used[0]:
                    vec[0], vec[1] = c * vec[0] - s * vec[1], s * vec[0] + c * vec[1]
        for i in range(3):
            if use_p[i]:
                p[i] += position_ned[i]
    return LocalSetpoint(
        (p[0], p[1], p[2]),
        (v[0], v[1], v[2]),
        (a[0], a[1], a[2]),
        float(yaw) if use_yaw else NAN,
        max(-yaw_rate_max, min(yaw_rate_max, float(yaw_rate))) if use_yr else NAN,
    )
