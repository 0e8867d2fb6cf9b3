"""The MAVSDK link's telemetry: MAVSDK's subscriptions fed into the shared decoder and state.

:class:`TelemetrySubscriptions` is one part of :class:`~companion.link.mavsdk_link.MavsdkLink`:
one coroutine per subscription (run as tasks the link owns), each turning MAVSDK's values into
what :class:`~companion.link.state.TelemetryDecoder` and
:class:`~companion.link.state.VehicleState` hold on pymavlink (see the ``mavsdk_link``
docstring for how the stamps compare).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.link.base import TelemetryWaits
from companion.link.modes import AutoModes
from companion.link.state import StatusText


@dataclass(frozen=True)
class _Msg:
    """A MAVLink message as :class:`TelemetryDecoder` reads it (pymavlink's attribute style)."""

    kind: str
    fields: dict[str, Any]

    def get_type(self) -> str:
        return self.kind

    def __getattr__(self, name: str) -> Any:
        if name == "fields":  # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        try:
            return self.fields[name]
        except KeyError:
            raise AttributeError(name) from None


class TelemetrySubscriptions(TelemetryWaits):
    """The subscription loops; ``MavsdkLink`` sets the attributes named here."""

    _telemetry: Any  # MAVSDK's TelemetryAsync
    _direct: Any  # MAVSDK's MavlinkDirectAsync
    _ardupilot_seen: bool

    def _mine(self, system_id: int, component_id: int) -> bool:
        if (system_id, component_id) == (self.cfg.target_system, self.cfg.target_component):
            return True
        self._state.counters.ignored_sources[(system_id, component_id)] += 1
        return False

    def _received(self) -> float:
        now = time.monotonic()
        self._state.counters.messages += 1
        self._state.last_telemetry_local_s = now
        self._changed.set()
        return now

    async def _heartbeats(self) -> None:
        async for m in self._direct.subscribe_message("HEARTBEAT"):
            if not self._mine(m.system_id, m.component_id):
                continue
            try:
                fields = json.loads(m.fields_json)
                self._select_modes(int(fields["autopilot"]))
                self._decoder.handle(_Msg("HEARTBEAT", fields), self._received())
            except (ValueError, KeyError, TypeError):
                self._state.counters.bad_data += 1

    def _select_modes(self, autopilot: int) -> None:
        """Note an ArduPilot HEARTBEAT (refused at connect); ``auto`` follows the field."""
        if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            self._ardupilot_seen = True
        if isinstance(self.modes, AutoModes):
            self.modes.select(autopilot)

    async def _attitudes(self) -> None:
        async for q in self._telemetry.subscribe_attitude_quaternion():
            # timestamp_us is the autopilot's time_boot_ms * 1000: the same stamp as on pymavlink.
            fields = {"time_boot_ms": int(q.timestamp_us) // 1000, "q1": q.w, "q2": q.x}
            fields.update({"q3": q.y, "q4": q.z})
            self._decoder.handle(_Msg("ATTITUDE_QUATERNION", fields), self._received())

    async def _positions(self) -> None:
        async for pv in self._telemetry.subscribe_position_velocity_ned():
            now = self._received()
            v = (pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s)
            if not all(math.isfinite(c) for c in v):
                continue
            s = self._state
            p = pv.position
            s.position_ned = (float(p.north_m), float(p.east_m), float(p.down_m))
            v_ned = (float(v[0]), float(v[1]), float(v[2]))
            # MAVSDK gives no stamp here: the clock's estimate at receipt
            s.record_velocity(v_ned, self.autopilot_time_us(now), now)

    async def _landed_states(self) -> None:
        async for landed in self._telemetry.subscribe_landed_state():
            self._received()
            self._state.landed_state = int(landed)  # MAVSDK's LandedState = MAV_LANDED_STATE

    async def _statustexts(self) -> None:
        async for st in self._telemetry.subscribe_status_text():
            # MAVSDK's StatusTextType counts up from DEBUG; MAV_SEVERITY counts down to it.
            severity = 7 - int(st.type)
            self._state.statustexts.append(StatusText(severity, str(st.text), self._received()))

    async def _homes(self) -> None:
        async for home in self._telemetry.subscribe_home():
            if math.isfinite(home.absolute_altitude_m):
                self._state.home_amsl_m = float(home.absolute_altitude_m)
