"""Multicopter land detector: is the vehicle in the air or on the ground?

Like PX4's, it decides from what the autopilot knows (estimate and its own thrust setpoint),
never from the simulator's ground contact: on the ground means low above home, slow, and
not pushing up, for LAND_DETECT_TIME_S; in the air means clearly above home or climbing.
"""

from __future__ import annotations

LAND_DETECT_ALT_M = 0.15
LAND_DETECT_SPEED = 0.25  # m/s, vertical
# Horizontal: as loose as PX4's LNDMC_XY_VEL_MAX default, since an estimate standing on the
# ground can read 0.1-0.3 m/s (sitl.vehicle.estimator), which a 0.25 m/s bound would take
# for flight and never land.
LAND_DETECT_XY_SPEED = 1.5  # m/s
LAND_DETECT_TIME_S = 0.3
LAND_THRUST_FRACTION = 0.8  # of hover throttle
TAKEOFF_ALT_M = 0.3
TAKEOFF_CLIMB_ALT_M = 0.05
TAKEOFF_CLIMB_SPEED = 0.2  # m/s up

TOOK_OFF = "took_off"
LANDED = "landed"


class LandDetector:
    def __init__(self, in_air: bool = False) -> None:
        self.in_air = in_air
        self._since: float | None = None

    def reset(self, in_air: bool) -> None:
        self.in_air = in_air
        self._since = None

    def update(
        self,
        t: float,
        altitude_m: float,
        velocity_ned: tuple[float, float, float],
        thrust_sp: float,
        hover_throttle: float,
        armed: bool,
    ) -> str | None:
        """Feed one estimate (altitude above home in m, NED velocity in m/s, normalized thrust
        setpoint); returns TOOK_OFF or LANDED when the state changes, else None."""
        vx, vy, vz = velocity_ned
        if not self.in_air:
            climbing = altitude_m > TAKEOFF_CLIMB_ALT_M and vz < -TAKEOFF_CLIMB_SPEED
            if armed and (altitude_m > TAKEOFF_ALT_M or climbing):
                self.in_air = True
                return TOOK_OFF
            return None
        slow = abs(vz) < LAND_DETECT_SPEED and vx * vx + vy * vy < LAND_DETECT_XY_SPEED**2
        low_thrust = thrust_sp < LAND_THRUST_FRACTION * hover_throttle or not armed
        if altitude_m < LAND_DETECT_ALT_M and slow and low_thrust:
            if self._since is None:
                self._since = t
            elif t - self._since >= LAND_DETECT_TIME_S:
                self.reset(False)
                return LANDED
        else:
            self._since = None
        return None
