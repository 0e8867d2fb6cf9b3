"""The attitude and thrust that hold a hovering vehicle still against a steady push.

A vehicle that starts hovering in a steady wind has been flying in it: its position hold is
tilted into the wind and its velocity loop's integrator holds what the drag pushes. Started
level, it would be blown off at the full push for the second its hold takes to react (1 m/s^2
carries the target out of a 648x486 image at 2 m within a second or two), which no real
vehicle hovering in that wind does.
"""

from __future__ import annotations

import math

from sitl.autopilot.quat import Quat, attitude_from_body_z
from sitl.vehicle.quadrotor import G, Quadrotor

Vec3 = tuple[float, float, float]


def hover_trim(
    vehicle: Quadrotor, yaw_rad: float, wind_ned: Vec3, extra_m_s2: Vec3 = (0.0, 0.0, 0.0)
) -> tuple[Quat, Vec3]:
    """(attitude, push) of ``vehicle`` hovering at rest at heading ``yaw_rad`` (rad) in the
    steady air velocity ``wind_ned`` (m/s, NED), with a constant acceleration ``extra_m_s2``
    (m/s^2, NED) besides: ``push`` (m/s^2, NED) is what the drag and ``extra_m_s2`` accelerate it
    with at rest, and the attitude (body FRD -> NED) is the one whose thrust cancels it, as a
    position hold flies it (the thrust along -body z; its magnitude is ``|g e3 + push|``).
    The drag depends on the attitude (per body axis), so it is evaluated at the trimmed one
    once more; ``vehicle`` is left as it was."""
    saved = vehicle.quaternion
    try:
        q = saved
        push: Vec3 = (0.0, 0.0, 0.0)
        for _ in range(2):
            vehicle.quaternion = q
            drag = vehicle.drag_accel_ned(wind_ned)
            push = (
                drag[0] + extra_m_s2[0],
                drag[1] + extra_m_s2[1],
                drag[2] + extra_m_s2[2],
            )
            f = (push[0], push[1], G + push[2])
            n = math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2)
            q = attitude_from_body_z((f[0] / n, f[1] / n, f[2] / n), yaw_rad)
        return q, push
    finally:
        vehicle.quaternion = saved
