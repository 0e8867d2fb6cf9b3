"""COMMAND_LONG / COMMAND_INT for the autopilot component, answered like PX4 answers them."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED
FORCE_MAGIC = 21196  # param2 of COMPONENT_ARM_DISARM that forces it, as in PX4


class StreamControl(Protocol):
    def send_once(self, link: Any, msg_id: int) -> bool: ...
    def set_interval(self, link: Any, msg_id: int, interval_us: float) -> bool: ...
    def report_interval(self, link: Any, msg_id: int) -> bool: ...


@dataclass(frozen=True)
class Command:
    """A command's number and its seven parameters, from COMMAND_LONG or COMMAND_INT."""

    command: int
    params: tuple[float, float, float, float, float, float, float]

    @staticmethod
    def from_message(msg: Any) -> Command:
        if msg.get_type() == "COMMAND_INT":
            # x, y are scaled integers (1e7 deg) for global frames; commands here only use z.
            p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return Command(int(msg.command), p)


class AutopilotCommands:
    """Maps commands onto the autopilot's API; returns the MAV_RESULT for COMMAND_ACK.

    The message-level commands go to ``streams``: ``send_once(link, msg_id)`` answers
    REQUEST_MESSAGE, ``set_interval(link, msg_id, interval_us)`` SET_MESSAGE_INTERVAL and
    ``report_interval(link, msg_id)`` GET_MESSAGE_INTERVAL; each returns whether it could.
    """

    def __init__(self, autopilot: Any, home_alt_m: float, streams: StreamControl) -> None:
        self._ap = autopilot
        self._home_alt_m = home_alt_m
        self._streams = streams

    def execute(self, t: float, cmd: Command, link: Any) -> int:
        p = cmd.params
        ap = self._ap
        c = cmd.command
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return DENIED
            return ap.command_arm(t, p[0] == 1.0, p[1] == FORCE_MAGIC)  # MAVSDK sends NaN
        if c == mavlink.MAV_CMD_NAV_TAKEOFF:
            return ap.command_takeoff(t, p[6], self._home_alt_m)
        if c == mavlink.MAV_CMD_NAV_LAND:
            return ap.command_land(t)
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            base, main, sub = _as_int(p[0]), _as_int(p[1]), _as_int(p[2])
            if base is None or main is None or not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return DENIED
            return ap.command_set_mode(t, main, sub or 0)
        msg_id = _as_int(p[0])
        if c in _MESSAGE_COMMANDS and msg_id is None:
            return DENIED
        if c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return ACCEPTED if self._streams.send_once(link, msg_id) else DENIED
        if c == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._streams.send_once(link, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return ACCEPTED
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if msg_id in getattr(ap, "fixed_rate_messages", ()):
                return FAILED  # PX4 keeps HEARTBEAT at 1 Hz (the personality says which)
            return ACCEPTED if self._streams.set_interval(link, msg_id, p[1]) else DENIED
        if c == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            return ACCEPTED if self._streams.report_interval(link, msg_id) else DENIED
        return UNSUPPORTED


_MESSAGE_COMMANDS = (
    mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
)


def _as_int(value: float) -> int | None:
    """A command parameter as an integer; None for NaN or infinity (clients send NaN = unset)."""
    return int(value) if math.isfinite(value) else None


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """PX4 custom_mode -> (main, sub): custom_mode = main << 16 | sub << 24."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
