"""What the link does differently for ArduCopter: GUID_OPTIONS and takeoff, as pure helpers.

Thrust semantics (the choice made here): ArduCopter reads SET_ATTITUDE_TARGET thrust in
GUIDED_NOGPS as a climb-rate command (0.5 = hold altitude, 0..1 -> -WPNAV_SPEED_DN..
+WPNAV_SPEED_UP) unless GUID_OPTIONS bit 3 (8) is set, when it is normalized collective thrust.
The companion's NMPC computes normalized thrust (hover at the hover thrust, docs/model.md
section 5), so on connect the link sets bit 3 (keeping every other bit) and reads it back; an
attitude OFFBOARD is refused if it could not, rather than flying thrust as a climb rate.
Velocity output (GUIDED) does not depend on the bit.
"""

from __future__ import annotations

GUID_OPTIONS = "GUID_OPTIONS"
THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3: SetAttitudeTarget_ThrustAsThrust
DEFAULT_TAKEOFF_M = 2.5  # m above home when the caller gives none (ArduCopter has no default)
TAKEOFF_REACHED = 0.95  # fraction of the takeoff altitude at which the climb counts as done
TAKEOFF_CLIMB_M_S = 0.5  # slowest climb assumed when sizing the takeoff wait (m/s)


def with_thrust_bit(guid_options: float) -> int:
    """GUID_OPTIONS with bit 3 set, every other bit as it was."""
    return int(guid_options) | THRUST_AS_THRUST


def thrust_is_thrust(guid_options: float) -> bool:
    """Whether SET_ATTITUDE_TARGET thrust means thrust (bit 3 set) for this GUID_OPTIONS."""
    return bool(int(guid_options) & THRUST_AS_THRUST)


def takeoff_done(altitude_m: float, target_m: float) -> bool:
    """The takeoff climb reached ``TAKEOFF_REACHED`` of the target (both m above home)."""
    return altitude_m >= TAKEOFF_REACHED * target_m


def takeoff_wait_s(target_m: float, slack_s: float) -> float:
    """Local seconds to allow the climb to ``target_m`` (at the slowest assumed rate)."""
    return target_m / TAKEOFF_CLIMB_M_S + slack_s
