"""The pymavlink link's flight commands and mode switching, PX4's and ArduCopter's.

:class:`FlightCommands` is one part of :class:`~companion.link.mavlink_link.MavlinkLink`: arm,
disarm, take off, land, hold, set a mode and start offboard control, each waiting until the
HEARTBEAT agrees. ArduCopter needs more than PX4 here (GUIDED for velocity, GUIDED_NOGPS for
attitude, GUID_OPTIONS for the thrust's meaning, a takeoff watched to its end): see
:mod:`companion.link.arducopter` for why.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time

from pymavlink.dialects.v20 import common as mavlink

from companion.link import arducopter as ac
from companion.link.errors import LinkError
from companion.link.mavlink_command import CommandExchange
from companion.link.modes import FlightMode, arducopter
from companion.link.setpoints import AttitudeSetpoint

log = logging.getLogger("companion.link")


class FlightCommands(CommandExchange):
    """Flight commands on :class:`CommandExchange`; ``MavlinkLink`` sets the attributes below."""

    # ArduCopter: GUID_OPTIONS bit 3 confirmed set (None: not ArduCopter or not tried)
    thrust_is_thrust: bool | None
    # ArduCopter: a GUIDED mode we asked for is on, so the setpoint kind picks the mode
    _guided_engaged: bool
    _guided_switch: asyncio.Task[None] | None

    async def arm(self) -> None:
        """Arm; returns once the HEARTBEAT shows armed."""
        await self._command_ok(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        await self._wait_armed(True)

    async def disarm(self, force: bool = False) -> None:
        """Disarm (``force``: even in the air, PX4's 21196); returns once the HEARTBEAT agrees."""
        await self._command_ok(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0 if force else 0.0)
        await self._wait_armed(False)

    async def takeoff(self, altitude_m: float | None = None) -> None:
        """NAV_TAKEOFF; ``altitude_m`` above home needs HOME_POSITION (param7 is AMSL).

        ArduCopter: GUIDED first (it takes off in GUIDED only), param7 is the altitude above
        home, and it stays in GUIDED: the call returns once the climb is done and the vehicle
        holds in LOITER, so the caller sees what PX4 does (takeoff, then hold).
        """
        if arducopter(self.modes) is not None:
            await self._arducopter_takeoff(
                ac.DEFAULT_TAKEOFF_M if altitude_m is None else altitude_m
            )
            return
        alt_amsl = math.nan
        if altitude_m is not None:
            if self._state.home_amsl_m is None:
                await self.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
                with contextlib.suppress(TimeoutError):
                    await self._wait_for(
                        lambda: self._state.home_amsl_m is not None, self.cfg.command_timeout_s
                    )
            if self._state.home_amsl_m is None:
                raise LinkError("takeoff altitude needs HOME_POSITION, which never arrived")
            alt_amsl = self._state.home_amsl_m + altitude_m
        nan = math.nan
        await self._command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, alt_amsl)
        # The ACK can beat the next HEARTBEAT: until one comes the state still shows the mode
        # the vehicle armed in (HOLD), which a caller waiting for "HOLD after the climb" takes
        # for the climb's end. PX4 has switched to TAKEOFF before it ACKs.
        await self._heartbeat_after(time.monotonic(), "NAV_TAKEOFF")

    async def land(self) -> None:
        self._guided_engaged = False
        nan = math.nan
        await self._command_ok(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan)

    async def set_mode(self, mode: FlightMode, wait: bool = True) -> None:
        if mode is not FlightMode.OFFBOARD:
            self._guided_engaged = False
        await self._command_ok(mavlink.MAV_CMD_DO_SET_MODE, *self.modes.set_mode_params(mode))
        if wait:
            await self.wait_mode(mode, self.cfg.mode_timeout_s)

    async def hold(self) -> None:
        await self.set_mode(FlightMode.HOLD)

    async def start_offboard(self) -> None:
        """OFFBOARD once ``offboard_prime_s`` (autopilot s) of setpoints have been streamed."""
        await self._prime_offboard(2)
        copter = arducopter(self.modes)
        if copter is None:
            await self.set_mode(FlightMode.OFFBOARD)
            return
        # ArduCopter: GUIDED takes velocity setpoints, GUIDED_NOGPS attitude ones.
        attitude = isinstance(self._setpoint, AttitudeSetpoint)
        if attitude and not self.thrust_is_thrust:
            raise LinkError(
                "ArduCopter attitude control needs GUID_OPTIONS bit 3 (thrust as thrust),"
                " which could not be set: it would read our thrust as a climb rate"
            )
        await self._command_ok(mavlink.MAV_CMD_DO_SET_MODE, *copter.offboard_params(attitude))
        await self.wait_mode(FlightMode.OFFBOARD, self.cfg.mode_timeout_s)
        self._guided_engaged = True

    def _follow_setpoint_kind(self) -> None:
        """ArduCopter in a GUIDED mode we asked for: a setpoint of the other kind (attitude vs
        velocity; the daemon holds with velocity whatever its output) needs the other mode,
        GUIDED_NOGPS vs GUIDED, which a task owned by the link requests. PX4's OFFBOARD takes
        both kinds, so nothing is done there."""
        copter = arducopter(self.modes)
        if copter is None or not self._guided_engaged:
            return
        if self._state.mode is not FlightMode.OFFBOARD:
            self._guided_engaged = False  # left GUIDED (pilot, failsafe): not ours to undo
            return
        attitude = isinstance(self._setpoint, AttitudeSetpoint)
        params = copter.offboard_params(attitude)
        if self._state.custom_mode == int(params[1]):
            return
        if self._guided_switch is not None and not self._guided_switch.done():
            return
        if attitude and not self.thrust_is_thrust:
            return  # start_offboard refused attitude output already; never fly climb rates
        self._guided_switch = self._spawn(self._switch_guided(params), "guided-switch")

    async def _switch_guided(self, params: tuple[float, float, float]) -> None:
        try:
            await self._command_ok(mavlink.MAV_CMD_DO_SET_MODE, *params)
            await self._wait_for(
                lambda: self._state.custom_mode == int(params[1]), self.cfg.mode_timeout_s
            )
        except (LinkError, TimeoutError) as exc:
            # The next setpoint retries; a hold or land asked meanwhile wins anyway.
            log.warning("switching GUIDED mode to %d: %r", int(params[1]), exc)

    async def _arducopter_thrust_as_thrust(self) -> None:
        """Set GUID_OPTIONS bits 3 and 4: attitude thrust is thrust, velocity is velocity
        (companion.link.arducopter)."""
        try:
            current = await self.get_param(ac.GUID_OPTIONS)
            if ac.with_companion_bits(current) != int(current):
                current = await self.set_param(
                    ac.GUID_OPTIONS, float(ac.with_companion_bits(current)), int32=True
                )
        except (TimeoutError, LinkError) as exc:
            log.warning("GUID_OPTIONS: %s; attitude output will be refused", exc)
            self.thrust_is_thrust = False
            return
        self.thrust_is_thrust = ac.thrust_is_thrust(current)
        log.info("GUID_OPTIONS = %d (thrust as thrust: %s)", current, self.thrust_is_thrust)
        if not int(current) & ac.NO_POSITION_XY:
            log.warning("GUID_OPTIONS bit 4 not set: GUIDED also holds the integrated position")

    async def _arducopter_takeoff(self, altitude_m: float) -> None:
        if self._state.mode is not FlightMode.OFFBOARD:
            await self.set_mode(FlightMode.OFFBOARD)  # GUIDED
        nan = math.nan
        await self._command_ok(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, altitude_m)
        ground = self._state.position_ned

        def climbed() -> bool:
            p = self._state.position_ned
            base = 0.0 if ground is None else ground[2]
            return p is not None and ac.takeoff_done(base - p[2], altitude_m)

        try:
            await self._wait_for(climbed, ac.takeoff_wait_s(altitude_m, self.cfg.mode_timeout_s))
        except TimeoutError:
            raise LinkError(f"takeoff to {altitude_m:g} m accepted but not reached") from None
        await self.set_mode(FlightMode.HOLD)  # BRAKE (or LOITER): hold, as PX4 after takeoff
