"""The vehicle link the profile asks for (``link.backend``)."""

from __future__ import annotations

from companion.link.config import LinkConfig
from companion.link.interface import VehicleLink


def make_link(cfg: LinkConfig, hover_thrust: float | None = None) -> VehicleLink:
    """A :class:`VehicleLink` on ``cfg.backend``: pymavlink, or MAVSDK 4 (imported only then).

    ``hover_thrust`` (0..1): the level-hold thrust the mavsdk backend's watchdog streams when
    the caller stalls in attitude mode (the pymavlink backend has no watchdog and ignores it).

    MAVSDK with ArduCopter is refused, never replaced by the other backend: a ``LinkConfig``
    saying ``backend: mavsdk, autopilot: arducopter`` cannot be built (ProfileError naming
    ``link.backend``), and with ``autopilot: auto`` the mavsdk link's ``connect`` raises
    :class:`~companion.link.errors.LinkConfigError` on an ArduPilot HEARTBEAT
    (see :mod:`companion.link.mavsdk_link` for why).
    """
    if cfg.backend == "mavsdk":
        from companion.link.mavsdk_link import MavsdkLink

        return MavsdkLink(cfg, hover_thrust=hover_thrust)
    from companion.link.mavlink_link import MavlinkLink

    return MavlinkLink(cfg)
