"""PX4's PARAM protocol over a live parameter store the autopilot reads every update.

Integer parameters travel byte-wise in the float field, as PX4 sends them (it advertises
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE in AUTOPILOT_VERSION); with ``bytewise=False``
they travel as the float of their value, as ArduPilot sends them.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from sitl.schema import ProfileError

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32


def int_to_wire(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def wire_to_int(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


class ParamServer:
    """Holds ``values`` (the dict the autopilot reads) and answers PARAM_* messages."""

    def __init__(
        self,
        defaults: dict[str, tuple[float, str]],
        validate: Callable[[str, float], str | None],
        initial: dict[str, float] | None = None,
        bytewise: bool = True,
    ) -> None:
        self.bytewise = bytewise
        self.types = {
            name: (INT32 if kind == "INT32" else REAL32) for name, (_, kind) in defaults.items()
        }
        self.values: dict[str, float] = {name: float(v) for name, (v, _) in defaults.items()}
        self._validate = validate
        self.names = sorted(self.values)
        for name, value in (initial or {}).items():
            reason = self.set(name, value)
            if reason:
                raise ProfileError(f"sitl.params.{name}", reason)

    def set(self, name: str, value: float) -> str | None:
        """Set a parameter; returns the reason it was refused, or None."""
        if name not in self.values:
            return "unknown parameter"
        if not math.isfinite(value):
            return "not a finite number"
        if self.types[name] == INT32 and value != int(value):
            return "must be an integer"
        reason = self._validate(name, float(value))
        if reason:
            return reason
        self.values[name] = float(value)
        return None

    def encode(self, mav: mavlink.MAVLink, name: str) -> mavlink.MAVLink_param_value_message:
        kind = self.types[name]
        value = self.values[name]
        wire = int_to_wire(int(value)) if kind == INT32 and self.bytewise else value
        return mav.param_value_encode(
            name.encode(), wire, kind, len(self.names), self.names.index(name)
        )

    def handle(
        self, msg: mavlink.MAVLink_message, mav: mavlink.MAVLink, emit: Callable[[int, str], None]
    ) -> list[mavlink.MAVLink_message]:
        """Answer PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET; returns the replies."""
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            return [self.encode(mav, name) for name in self.names]
        if kind == "PARAM_REQUEST_READ":
            name = _param_name(msg.param_id)
            if msg.param_index >= 0:
                if msg.param_index >= len(self.names):
                    return []
                name = self.names[msg.param_index]
            return [self.encode(mav, name)] if name in self.values else []
        if kind == "PARAM_SET":
            name = _param_name(msg.param_id)
            if name not in self.values:
                emit(mavlink.MAV_SEVERITY_WARNING, f"Param {name} unknown")
                return []
            value = msg.param_value
            if self.types[name] == INT32:
                bytewise = self.bytewise and msg.param_type == INT32
                value = float(wire_to_int(value)) if bytewise else value
            reason = self.set(name, value)
            if reason:
                emit(mavlink.MAV_SEVERITY_WARNING, f"Param {name} rejected: {reason}")
            # PX4 answers with the value it now holds, whether or not it changed.
            return [self.encode(mav, name)]
        return []


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.split("\x00", 1)[0]
