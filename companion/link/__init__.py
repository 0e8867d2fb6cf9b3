"""The companion's link to its autopilot (MAVLink): telemetry, commands, setpoint stream.

Program against :class:`VehicleLink`; :class:`MavlinkLink` is the pymavlink backend
(``mavlink_link`` and its parts ``mavlink_command``, ``mavlink_flight``, ``mavlink_stream``),
``MavsdkLink`` the MAVSDK one (``mavsdk_link``, ``mavsdk_telemetry``, ``mavsdk_offboard``,
``mavsdk_flight``; imported only by :func:`companion.link.factory.make_link`). What both do
alike is in ``base`` (waits, tasks, setpoint record) and ``common`` (MAVLink names).
"""

from companion.link.config import LinkConfig, load_link_config, with_instance
from companion.link.errors import (
    CommandRejectedError,
    CommandTimeoutError,
    ConnectTimeoutError,
    LinkClosedError,
    LinkConfigError,
    LinkError,
    ModeTimeoutError,
    NoSetpointError,
)
from companion.link.interface import SentSetpoint, VehicleLink
from companion.link.mavlink_link import MavlinkLink
from companion.link.modes import ArduCopterModes, FlightMode, Px4Modes
from companion.link.setpoints import (
    AttitudeSetpoint,
    Setpoint,
    VelocitySetpoint,
    hold_attitude,
    hold_like,
    hold_velocity,
)
from companion.link.state import AttitudeSample, VehicleState

__all__ = [
    "ArduCopterModes",
    "AttitudeSample",
    "AttitudeSetpoint",
    "CommandRejectedError",
    "CommandTimeoutError",
    "ConnectTimeoutError",
    "FlightMode",
    "LinkClosedError",
    "LinkConfig",
    "LinkConfigError",
    "LinkError",
    "MavlinkLink",
    "ModeTimeoutError",
    "NoSetpointError",
    "Px4Modes",
    "SentSetpoint",
    "Setpoint",
    "VehicleLink",
    "VehicleState",
    "VelocitySetpoint",
    "hold_attitude",
    "hold_like",
    "hold_velocity",
    "load_link_config",
    "with_instance",
]
