"""What the link does differently for ArduCopter: GUID_OPTIONS, takeoff, setpoints (pure).

Thrust semantics (the choice made here): ArduCopter reads SET_ATTITUDE_TARGET thrust in
GUIDED_NOGPS as a climb-rate command (0.5 = hold altitude, 0..1 -> -WPNAV_SPEED_DN..
+WPNAV_SPEED_UP) unless GUID_OPTIONS bit 3 (8) is set, when it is normalized collective thrust.
The companion's NMPC computes normalized thrust (hover at the hover thrust, docs/model.md
section 5), so on connect the link sets bit 3 (keeping every other bit) and reads it back; an
attitude OFFBOARD is refused if it could not, rather than flying thrust as a climb rate.
Velocity output (GUIDED) does not depend on the bit.

Bit 4 (16, DoNotStabilizePositionXY) is set with it: in GUIDED velocity control ArduCopter
otherwise also holds the position its desired velocity integrates to, and a vehicle that lags
that position is flown faster than the velocity sent until it has caught up.

Setpoints, as ArduCopter's source reads them:

- SET_ATTITUDE_TARGET goes out with type_mask 7 (every body rate ignored): ArduCopter drops a
  mask that ignores only roll and pitch rate (3) as ill-defined body rates. The yaw comes from
  the quaternion alone, which the NMPC's attitude form builds at ``psi + psidot delta``.
- Thrust is sent as the NMPC's collective thrust. ArduCopter divides it by the cosine of the
  vehicle's measured tilt (its angle boost, ATC_ANGLE_BOOST, on by default), so its vertical
  share is the thrust sent, ``1 / cos(tilt)`` more than the NMPC asked for (0.4 % at 5 deg,
  1.5 % at 10 deg; the closed loop takes it up). Sending ``thrust cos(tilt of q)`` instead
  cancels it only in a steady tilt: the measured tilt lags the commanded one, and against the
  SITL's ArduCopter (which models the boost) the paper scenario then ended 0.06-0.75 m off
  instead of 0.01 m. ATC_ANGLE_BOOST = 0 makes the thrust exactly PX4's collective thrust.
- A velocity with an acceleration feed-forward is "this velocity now, changing at this rate":
  ArduCopter integrates the acceleration into its velocity target between messages, and its
  shaping flies a feed-forward that the velocities sent do not follow as extra velocity
  (about ``a / 2 s`` at its defaults). The NMPC's velocity is the one due at the end of its
  interval, so the link sends, at every send, the velocity of the moment on the line from
  where ArduCopter's target is to the velocity due (:class:`VelocityLine`), with that line's
  slope as the feed-forward, and once the interval is over the velocity due alone (a stale
  setpoint holds a velocity, it does not accelerate).
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.link.setpoints import VelocitySetpoint

GUID_OPTIONS = "GUID_OPTIONS"
THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3: SetAttitudeTarget_ThrustAsThrust
NO_POSITION_XY = 16  # GUID_OPTIONS bit 4: DoNotStabilizePositionXY
COMPANION_BITS = THRUST_AS_THRUST | NO_POSITION_XY
DEFAULT_TAKEOFF_M = 2.5  # m above home when the caller gives none (ArduCopter has no default)
TAKEOFF_REACHED = 0.95  # fraction of the takeoff altitude at which the climb counts as done
TAKEOFF_CLIMB_M_S = 0.5  # slowest climb assumed when sizing the takeoff wait (m/s)


def with_thrust_bit(guid_options: float) -> int:
    """GUID_OPTIONS with bit 3 set, every other bit as it was."""
    return int(guid_options) | THRUST_AS_THRUST


def with_companion_bits(guid_options: float) -> int:
    """GUID_OPTIONS with bits 3 and 4 set (thrust as thrust; velocity control that does not
    also hold the position its velocities integrate to), every other bit as it was."""
    return int(guid_options) | COMPANION_BITS


def thrust_is_thrust(guid_options: float) -> bool:
    """Whether SET_ATTITUDE_TARGET thrust means thrust (bit 3 set) for this GUID_OPTIONS."""
    return bool(int(guid_options) & THRUST_AS_THRUST)


def takeoff_done(altitude_m: float, target_m: float) -> bool:
    """The takeoff climb reached ``TAKEOFF_REACHED`` of the target (both m above home)."""
    return altitude_m >= TAKEOFF_REACHED * target_m


def takeoff_wait_s(target_m: float, slack_s: float) -> float:
    """Local seconds to allow the climb to ``target_m`` (at the slowest assumed rate)."""
    return target_m / TAKEOFF_CLIMB_M_S + slack_s


@dataclass(frozen=True)
class VelocityLine:
    """The velocity ArduCopter is sent over one NMPC interval: from ``start`` (m/s, NED) at
    the setpoint's time to ``end`` (m/s, NED) ``duration_s`` later, with the constant
    acceleration that joins them as the feed-forward; ``end`` alone from then on."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    duration_s: float
    yaw_rate: float

    def velocity(self, elapsed_s: float) -> tuple[float, float, float]:
        """The velocity on the line ``elapsed_s`` s after its start (``end`` past it)."""
        if self.duration_s <= 0.0 or elapsed_s >= self.duration_s:
            return self.end
        f = max(0.0, elapsed_s) / self.duration_s
        return tuple(a + (b - a) * f for a, b in zip(self.start, self.end, strict=True))  # type: ignore[return-value]

    def at(self, elapsed_s: float) -> VelocitySetpoint:
        """The setpoint to send ``elapsed_s`` s after the line's start."""
        if self.duration_s <= 0.0 or elapsed_s >= self.duration_s:
            return VelocitySetpoint(self.end, None, self.yaw_rate)
        accel = tuple((b - a) / self.duration_s for a, b in zip(self.start, self.end, strict=True))
        return VelocitySetpoint(
            self.velocity(elapsed_s),
            accel,  # type: ignore[arg-type]
            self.yaw_rate,
            self.duration_s - max(0.0, elapsed_s),
        )


def velocity_line(
    sp: VelocitySetpoint, previous: VelocityLine | None, previous_elapsed_s: float
) -> VelocityLine | None:
    """The line that brings ArduCopter's velocity target to ``sp.v_ned`` at ``sp.due_in_s``.

    It starts where the previous line has brought the target by now (``previous_elapsed_s``
    after its start), so the target never jumps and every velocity sent lies between two the
    NMPC asked for: ArduCopter flies the NMPC's velocities, its bound included, not a
    feed-forward integrated on top of them. Without a previous line it starts at the velocity
    of the moment, ``v_ned - accel due_in_s``. None (send ``sp`` as it is) without a
    feed-forward or ``due_in_s``.
    """
    if sp.accel_ned is None or sp.due_in_s is None:
        return None
    if previous is not None:
        start = previous.velocity(previous_elapsed_s)
    else:
        start = tuple(v - a * sp.due_in_s for v, a in zip(sp.v_ned, sp.accel_ned, strict=True))  # type: ignore[assignment]
    return VelocityLine(start, sp.v_ned, sp.due_in_s, sp.yaw_rate)  # type: ignore[arg-type]
