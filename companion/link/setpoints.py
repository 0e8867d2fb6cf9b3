"""Setpoints the link streams to the autopilot, and their MAVLink encodings (pure functions).

Frames: quaternions are (w, x, y, z) rotating body FRD into NED; velocities and accelerations
are NED (m/s, m/s^2); yaw rates are rad/s about body z (down) for attitude setpoints and about
NED z (down) for velocity setpoints, as MAVLink defines them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from companion.rotations import quat_from_euler

# SET_ATTITUDE_TARGET: ignore body roll and pitch rate -> attitude + yaw rate + thrust (3).
ATTITUDE_TYPE_MASK = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
)
# ... or every body rate ignored -> attitude (its yaw included) + thrust (7): ArduCopter drops
# 3 as ill-defined body rates.
ATTITUDE_ONLY_TYPE_MASK = ATTITUDE_TYPE_MASK | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
_POS_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_ACC_IGNORE = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
# SET_POSITION_TARGET_LOCAL_NED: velocity + acceleration feed-forward + yaw rate (1031) ...
VELOCITY_ACCEL_TYPE_MASK = _POS_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
# ... or velocity + yaw rate only (1479).
VELOCITY_TYPE_MASK = VELOCITY_ACCEL_TYPE_MASK | _ACC_IGNORE


def _finite(values: tuple[float, ...], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite, got {values}")


@dataclass(frozen=True)
class AttitudeSetpoint:
    """Attitude ``q`` (w, x, y, z; body FRD -> NED), body yaw rate (rad/s), thrust in 0..1.

    ``thrust`` is the autopilot's normalized collective thrust (PX4: hover at its hover thrust).
    """

    q: tuple[float, float, float, float]
    yaw_rate: float = 0.0
    thrust: float = 0.5

    def __post_init__(self) -> None:
        _finite((*self.q, self.yaw_rate, self.thrust), "attitude setpoint")
        norm = math.sqrt(sum(c * c for c in self.q))
        if abs(norm - 1.0) > 1e-3:
            raise ValueError(f"attitude setpoint q must be a unit quaternion, |q| = {norm:.6f}")
        if not 0.0 <= self.thrust <= 1.0:
            raise ValueError(f"attitude setpoint thrust must be in 0..1, got {self.thrust}")


@dataclass(frozen=True)
class VelocitySetpoint:
    """Velocity (m/s, NED), optional acceleration feed-forward (m/s^2, NED), yaw rate (rad/s).

    ``due_in_s``: the velocity is the one due that many seconds after the setpoint is set (the
    NMPC's interval), ``accel_ned`` its rate of change until then; None: the velocity now. PX4
    flies ``v_ned`` with the feed-forward as given; ArduCopter integrates the feed-forward into
    the velocity itself, so its link sends the velocity of the moment on a line to ``v_ned``
    instead (:class:`companion.link.arducopter.VelocityLine`).
    """

    v_ned: tuple[float, float, float]
    accel_ned: tuple[float, float, float] | None = None
    yaw_rate: float = 0.0
    due_in_s: float | None = None

    def __post_init__(self) -> None:
        _finite((*self.v_ned, *(self.accel_ned or ()), self.yaw_rate), "velocity setpoint")
        if self.due_in_s is not None and not (math.isfinite(self.due_in_s) and self.due_in_s >= 0):
            raise ValueError(f"velocity setpoint due_in_s must be >= 0 s, got {self.due_in_s}")


Setpoint = AttitudeSetpoint | VelocitySetpoint
__all__ = ["AttitudeSetpoint", "Setpoint", "VelocitySetpoint", "encode_setpoint", "quat_from_euler"]


def hold_velocity(
    error_ned: Sequence[float] = (0.0, 0.0, 0.0),
    accel_ned: tuple[float, float, float] | None = None,
) -> VelocitySetpoint:
    """Hold: zero true velocity and zero yaw rate. The target is in the autopilot's terms:
    ``error_ned`` (m/s, NED), what its velocity estimate has on top of the truth, where
    measured; its loop, closing on the estimate, then holds the vehicle still.
    ``accel_ned`` (m/s^2, NED): a feed-forward that cancels a known push (none: None)."""
    return VelocitySetpoint(tuple(float(v) for v in error_ned), accel_ned, 0.0)


def climb_velocity(rate_m_s: float) -> VelocitySetpoint:
    """Climb straight up at ``rate_m_s`` (m/s; NED velocity (0, 0, -rate)), no yaw rate."""
    return VelocitySetpoint((0.0, 0.0, -rate_m_s), None, 0.0)


def hold_attitude(yaw: float, hover_thrust: float) -> AttitudeSetpoint:
    """Hold: level attitude at heading ``yaw`` (rad, NED) with the hover thrust (0..1)."""
    return AttitudeSetpoint(quat_from_euler(0.0, 0.0, yaw), 0.0, hover_thrust)


def hold_like(sp: Setpoint, yaw: float, hover_thrust: float) -> Setpoint:
    """The hold setpoint of the same kind as ``sp`` (the autopilot keeps its control mode)."""
    if isinstance(sp, AttitudeSetpoint):
        return hold_attitude(yaw, hover_thrust)
    return hold_velocity()


def encode_setpoint(
    mav: mavlink.MAVLink,
    sp: Setpoint,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    attitude_type_mask: int = ATTITUDE_TYPE_MASK,
) -> mavlink.MAVLink_message:
    """SET_ATTITUDE_TARGET (``attitude_type_mask``: 3, or 7 for ArduCopter, which then reads
    the yaw from ``q`` alone) or SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED)."""
    t_ms = int(time_boot_ms) & 0xFFFFFFFF
    if isinstance(sp, AttitudeSetpoint):
        ignored = attitude_type_mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
        yaw_rate = 0.0 if ignored else sp.yaw_rate
        return mav.set_attitude_target_encode(
            t_ms, target_system, target_component, attitude_type_mask, list(sp.q),
            0.0, 0.0, yaw_rate, sp.thrust,
        )  # fmt: skip
    accel = sp.accel_ned or (0.0, 0.0, 0.0)
    mask = VELOCITY_TYPE_MASK if sp.accel_ned is None else VELOCITY_ACCEL_TYPE_MASK
    return mav.set_position_target_local_ned_encode(
        t_ms, target_system, target_component, mavlink.MAV_FRAME_LOCAL_NED, mask,
        0.0, 0.0, 0.0, *sp.v_ned, *accel, 0.0, sp.yaw_rate,
    )  # fmt: skip
