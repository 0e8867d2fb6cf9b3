"""MAVLink's command and result names and its message-interval encoding, alike in both backends.

Both backends name a command in their errors and logs the way pymavlink's ``common`` dialect
does, so a message reads the same whichever one the profile picked.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink


def command_name(command: int) -> str:
    """``MAV_CMD_COMPONENT_ARM_DISARM`` for 400, or ``MAV_CMD_<n>`` if unknown."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD_{command}"


def result_name(result: int) -> str:
    """``MAV_RESULT_ACCEPTED`` for 0, or ``MAV_RESULT_<n>`` if unknown."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT_{result}"


def message_interval_us(rate_hz: float) -> float:
    """MAV_CMD_SET_MESSAGE_INTERVAL's param2 for ``rate_hz`` (-1: stop the stream)."""
    return -1.0 if rate_hz <= 0 else 1e6 / rate_hz
