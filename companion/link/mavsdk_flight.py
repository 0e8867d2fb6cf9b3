"""The MAVSDK link's commands: MAVSDK actions, COMMAND_LONG through ``mavlink_direct``, modes.

:class:`ActionCommands` is one part of :class:`~companion.link.mavsdk_link.MavsdkLink`: arm,
disarm, take off, land and hold through MAVSDK's ``action`` plugin; other modes and
SET_MESSAGE_INTERVAL as COMMAND_LONG through ``mavlink_direct``; OFFBOARD through the sender
task's ``offboard.start`` (:mod:`companion.link.mavsdk_offboard`), so MAVSDK knows it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.link.base import TelemetryWaits
from companion.link.common import command_name, message_interval_us
from companion.link.errors import CommandRejectedError, CommandTimeoutError
from companion.link.modes import FlightMode


class ActionCommands(TelemetryWaits):
    """Commands on MAVSDK's plugins; ``MavsdkLink`` sets the attributes named here."""

    _action: Any  # MAVSDK's ActionAsync
    _direct: Any  # MAVSDK's MavlinkDirectAsync
    _call: Callable[..., Any]
    _check_open: Callable[[], None]
    _start_offboard_now: Callable[[], Any]

    async def _run_action(self, command: int, name: str, call: Callable[[], Any]) -> None:
        """Run one ``action`` call; its ActionError becomes a rejection or a timeout."""
        from mavsdk.asyncio.plugins.action import ActionError, ActionResult

        self._check_open()
        try:
            await self._call(name, call())
        except ActionError as exc:
            result = exc.result
            if result == ActionResult.TIMEOUT:
                raise CommandTimeoutError(
                    command, name, self.cfg.command_retries + 1, self.cfg.command_timeout_s
                ) from None
            raise CommandRejectedError(command, name, int(result), result.name) from None

    async def command(self, command: int, *params: float) -> int:
        """COMMAND_LONG through ``mavlink_direct``; the MAV_RESULT of its final COMMAND_ACK."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectError, MavlinkMessage

        self._check_open()
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG has 7 parameters, got {len(params)}")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        fields: dict[str, Any] = {
            "target_system": self.cfg.target_system,
            "target_component": self.cfg.target_component,
            "command": command,
            "confirmation": 0,
        }
        fields.update({f"param{i + 1}": v for i, v in enumerate(p)})
        msg = MavlinkMessage(
            "COMMAND_LONG",
            self.cfg.source_system,
            self.cfg.own_component,
            self.cfg.target_system,
            self.cfg.target_component,
            json.dumps(fields),
        )
        name = command_name(command)
        try:
            ack = await self._call(name, self._direct.send_command(msg))
        except MavlinkDirectError as exc:
            raise CommandTimeoutError(
                command, name, self.cfg.command_retries + 1, self.cfg.command_timeout_s
            ) from exc
        return int(json.loads(ack.fields_json)["result"])

    async def arm(self) -> None:
        """Arm; returns once the HEARTBEAT shows armed."""
        await self._run_action(400, "MAV_CMD_COMPONENT_ARM_DISARM", self._action_api.arm)
        await self._wait_armed(True)

    async def disarm(self, force: bool = False) -> None:
        """Disarm (``force``: MAVSDK's kill, i.e. even in the air); once the HEARTBEAT agrees."""
        api = self._action_api
        call = api.kill if force else api.disarm
        await self._run_action(400, "MAV_CMD_COMPONENT_ARM_DISARM", call)
        await self._wait_armed(False)

    @property
    def _action_api(self) -> Any:
        self._check_open()
        return self._action

    async def takeoff(self, altitude_m: float | None = None) -> None:
        """Take off to ``altitude_m`` above home (MAVSDK sets MIS_TAKEOFF_ALT first)."""
        api = self._action_api
        if altitude_m is not None:
            await self._run_action(
                22, "MAV_CMD_NAV_TAKEOFF", lambda: api.set_takeoff_altitude(float(altitude_m))
            )
        await self._run_action(22, "MAV_CMD_NAV_TAKEOFF", api.takeoff)
        # As in the pymavlink link: the mode shown after the ACK is the armed one until the
        # next HEARTBEAT.
        await self._heartbeat_after(time.monotonic(), "NAV_TAKEOFF")

    async def land(self) -> None:
        await self._run_action(21, "MAV_CMD_NAV_LAND", self._action_api.land)

    async def hold(self) -> None:
        await self._run_action(176, "MAV_CMD_DO_SET_MODE", self._action_api.hold)
        await self.wait_mode(FlightMode.HOLD, self.cfg.mode_timeout_s)

    async def set_mode(self, mode: FlightMode, wait: bool = True) -> None:
        """Request ``mode`` (OFFBOARD through MAVSDK's offboard.start, so MAVSDK knows it)."""
        if mode is FlightMode.OFFBOARD:
            await self._start_offboard_now()
        else:
            result = await self.command(
                mavlink.MAV_CMD_DO_SET_MODE, *self.modes.set_mode_params(mode)
            )
            if result != mavlink.MAV_RESULT_ACCEPTED:
                raise CommandRejectedError(
                    mavlink.MAV_CMD_DO_SET_MODE, "MAV_CMD_DO_SET_MODE", result, f"result {result}"
                )
        if wait:
            await self.wait_mode(mode, self.cfg.mode_timeout_s)

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL at ``rate_hz`` (autopilot clock; 0 stops the stream)."""
        interval_us = message_interval_us(rate_hz)
        return await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us)

    async def start_offboard(self) -> None:
        """OFFBOARD once ``offboard_prime_s`` (autopilot s) of setpoints have been streamed."""
        await self._prime_offboard(1)
        await self.set_mode(FlightMode.OFFBOARD)
