"""The MAVSDK link's setpoints: MAVSDK Offboard calls, one sender task, and a watchdog.

:class:`OffboardStream` is one part of :class:`~companion.link.mavsdk_link.MavsdkLink`. Only
its sender task touches MAVSDK's Offboard plugin (setpoints, ``offboard.start``, retiring the
plugin to stop MAVSDK's re-sending), in the order they were asked for, so the plugin is never
destroyed under a running call. The ``mavsdk_link`` docstring says how setpoints map onto
MAVSDK's calls and why the watchdog is needed.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
from collections.abc import Callable
from typing import Any

from companion.link.base import TelemetryWaits
from companion.link.errors import CommandRejectedError, LinkClosedError, NoSetpointError
from companion.link.modes import FlightMode
from companion.link.setpoints import AttitudeSetpoint, Setpoint, hold_like
from companion.rotations import roll_pitch_of, yaw_of

log = logging.getLogger("companion.link")

# s: a velocity setpoint's yaw rate r becomes a yaw target r * YAW_LEAD_S ahead of the heading;
# PX4's yaw P (MC_YAW_P, 2.8 by default and in the SITL) turns that error into a rate of about r.
YAW_LEAD_S = 0.35
WATCHDOG_CHECKS = 4  # watchdog checks per watchdog_s


def euler_from_quat(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad (ZYX) of ``q`` (w, x, y, z; body FRD -> NED)."""
    roll, pitch = roll_pitch_of(q)
    return roll, pitch, yaw_of(q)


def level_thrust(sp: AttitudeSetpoint) -> float:
    """The thrust (0..1) that keeps ``sp``'s vertical thrust once levelled: thrust cos(tilt)."""
    roll, pitch, _ = euler_from_quat(sp.q)
    return min(1.0, max(0.0, sp.thrust * math.cos(roll) * math.cos(pitch)))


class OffboardStream(TelemetryWaits):
    """The sender task's queue of Offboard work and the watchdog; ``MavsdkLink`` sets the
    attributes named here and spawns :meth:`_sender` and :meth:`_watchdog`."""

    hover_thrust: float | None
    watchdog_holds: int
    send_failures: int
    _system: Any  # MAVSDK's System
    _offboard: Any  # MAVSDK's OffboardAsync, owned by the sender task only
    _sender_task: asyncio.Task[None] | None
    _ops: collections.deque[tuple[str, Any]]
    _wake: asyncio.Event
    _setpoint_us: int | None
    _held: bool
    _call: Callable[..., Any]
    _check_open: Callable[[], None]

    @property
    def streaming(self) -> bool:
        return self._setpoint is not None

    def set_setpoint(self, sp: Setpoint, immediate: bool = True) -> None:
        """Replace the streamed setpoint; MAVSDK sends it at once and then every 50 ms (wall)
        by itself, so ``immediate`` makes no difference on this backend."""
        if self._closed or not self._opened or self._sender_task is None:
            raise LinkClosedError("link is not open")
        if self._setpoint is None:
            self.stream_started_us = self.autopilot_time_us()
        self._setpoint = sp
        self._setpoint_us = self.autopilot_time_us()
        self._held = False
        self._queue_setpoint(sp)

    def _queue_setpoint(self, sp: Setpoint) -> None:
        if self._ops and self._ops[-1][0] == "setpoint":
            self._ops[-1] = ("setpoint", sp)  # not sent yet: the newer one replaces it
        else:
            self._ops.append(("setpoint", sp))
        self._wake.set()

    def stop_streaming(self) -> None:
        """Forget the setpoint and end MAVSDK's re-sending (its Offboard plugin is destroyed
        by the sender as soon as no call of it runs, i.e. at once or after the running one)."""
        self._setpoint = None
        self._setpoint_us = None
        self.stream_started_us = None
        self._held = False
        self._ops = collections.deque(op for op in self._ops if op[0] != "setpoint")
        if self._sender_task is not None:
            self._ops.append(("retire", None))
            self._wake.set()

    def _mavsdk_setpoint(self, sp: Setpoint) -> tuple[str, Any]:
        """The Offboard method and argument for ``sp`` (see the module docstring)."""
        from mavsdk.asyncio.plugins.offboard import Attitude, VelocityNedYaw

        if isinstance(sp, AttitudeSetpoint):
            roll, pitch, yaw = euler_from_quat(sp.q)
            att = Attitude(math.degrees(roll), math.degrees(pitch), math.degrees(yaw), sp.thrust)
            return "set_attitude", att
        att = self._state.attitude
        heading = euler_from_quat(att.q)[2] if att is not None else 0.0
        yaw = heading + sp.yaw_rate * YAW_LEAD_S
        v = sp.v_ned
        if sp.accel_ned is not None:  # the velocity error whose P term is that acceleration
            gains = self.cfg.mavsdk_velocity_p
            v = tuple(c + a / k for c, a, k in zip(v, sp.accel_ned, gains, strict=True))
        return "set_velocity_ned", VelocityNedYaw(*v, math.degrees(yaw))

    async def _sender(self) -> None:
        """The only user of the Offboard plugin: setpoints, OFFBOARD start, retirement, in
        the order they were asked for."""
        from mavsdk.asyncio.plugins.offboard import OffboardAsync

        while True:
            if not self._ops:
                self._wake.clear()
                await self._wake.wait()
                continue
            kind, arg = self._ops.popleft()
            if kind == "exit":
                self._retire_offboard()
                return
            if kind == "retire":
                self._retire_offboard()
            elif kind == "setpoint":
                if self._offboard is None:
                    self._offboard = OffboardAsync(self._system)
                method, value = self._mavsdk_setpoint(arg)
                try:
                    await self._call(method, getattr(self._offboard, method)(value), 2.0)
                except Exception as exc:  # a failed send must not end the stream
                    self.send_failures += 1
                    log.warning("offboard %s failed: %s", method, exc)
                    continue
                self._record_sent(arg, self.autopilot_time_us())
            elif kind == "start":
                fut: asyncio.Future[None] = arg
                try:
                    if self._offboard is None:
                        raise NoSetpointError("setpoint streaming stopped before OFFBOARD")
                    await self._call("offboard.start", self._offboard.start())
                except Exception as exc:
                    if not fut.done():
                        fut.set_exception(exc)
                else:
                    if not fut.done():
                        fut.set_result(None)

    def _retire_offboard(self) -> None:
        if self._offboard is not None:
            self._offboard.destroy()
            self._offboard = None

    async def _watchdog(self) -> None:
        """Replace a setpoint the caller has not renewed for ``watchdog_s`` (autopilot time)
        while OFFBOARD is active by its hold setpoint; once per stall."""
        limit_us = self.cfg.watchdog_s * 1e6
        while True:
            await asyncio.sleep(self.clock.local_delay(self.cfg.watchdog_s / WATCHDOG_CHECKS))
            sp, since = self._setpoint, self._setpoint_us
            if sp is None or self._held or self._state.mode is not FlightMode.OFFBOARD:
                continue
            now = self.autopilot_time_us()
            if since is None:  # set before the clock had a sample
                self._setpoint_us = now
                continue
            if now is None or now - since < limit_us:
                continue
            hold = self._hold_for(sp)
            self._held = True
            if hold == sp:
                continue  # already a hold (a hand-back waiting for its mode): nothing to replace
            self.watchdog_holds += 1
            log.warning(
                "setpoint not renewed for %.2f s of autopilot time: streaming hold (%s)",
                (now - since) / 1e6,
                type(hold).__name__,
            )
            self._queue_setpoint(hold)

    def _hold_for(self, sp: Setpoint) -> Setpoint:
        att = self._state.attitude
        yaw = euler_from_quat(att.q)[2] if att is not None else 0.0
        if isinstance(sp, AttitudeSetpoint):
            thrust = self.hover_thrust if self.hover_thrust is not None else level_thrust(sp)
            return hold_like(sp, yaw, thrust)
        return hold_like(sp, yaw, 0.0)

    async def _start_offboard_now(self) -> None:
        self._check_open()
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._ops.append(("start", fut))
        self._wake.set()
        try:
            await fut
        except Exception as exc:
            from mavsdk.asyncio.plugins.offboard import OffboardError

            if isinstance(exc, OffboardError):
                raise CommandRejectedError(
                    176, "offboard.start", int(exc.result), exc.result.name
                ) from None
            raise
