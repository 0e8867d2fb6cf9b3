"""The desired pose the servo converges to (profile section ``desired``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.schema import positive


@dataclass(frozen=True)
class DesiredConfig:
    """Desired camera pose above the target.

    ``height_m`` is z* (m above the target plane), ``yaw_rad`` the desired yaw in NED.
    ``a_star_m2`` is the moment a* (m^2, metric image plane) at the desired pose; null means
    it is computed from the target geometry, a number means it was measured (taught) there.
    """

    height_m: float = field(default=1.0, metadata=positive())
    yaw_rad: float = 0.0
    a_star_m2: float | None = field(default=None, metadata=positive())
