"""What every backend of :class:`VehicleLink` does the same way: waiting on telemetry, owning
its tasks, and what surrounds commands and setpoints whichever way the backend sends them.

A backend builds on :class:`TelemetryWaits` (which makes the :class:`VehicleState`, the
:class:`AutopilotClock` and the decoder feeding them), sets the ``_changed`` event on every
telemetry update, and hands each received message to ``_decoder``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.link.clock import AutopilotClock
from companion.link.common import result_name
from companion.link.config import LinkConfig
from companion.link.errors import (
    ConnectTimeoutError,
    LinkError,
    ModeTimeoutError,
    NoSetpointError,
)
from companion.link.interface import SentSetpoint, SetpointListener, VehicleLink
from companion.link.modes import FlightMode, modes_for
from companion.link.setpoints import Setpoint
from companion.link.state import AttitudeSink, TelemetryDecoder, VehicleState

log = logging.getLogger("companion.link")


class TelemetryWaits(VehicleLink):
    """The clock, health, sinks, owned tasks, waits on the live state and the sent-setpoint
    record: concrete for every backend (which has ``streaming`` and ``set_message_interval``)."""

    streaming: bool
    set_message_interval: Callable[[int, float], Awaitable[int]]

    def __init__(self, cfg: LinkConfig, attitude_sinks: list[AttitudeSink] | None) -> None:
        self.cfg = cfg
        self.modes = modes_for(cfg.autopilot, cfg.arducopter_hold)
        self.clock = AutopilotClock()
        self._state = VehicleState()
        self._sinks: list[AttitudeSink] = list(attitude_sinks or [])
        self._decoder = TelemetryDecoder(
            self._state, self.clock, self.modes, self._sinks, self._mode_changed
        )
        self._tasks: set[asyncio.Task[Any]] = set()
        self._changed = asyncio.Event()
        self._setpoint: Setpoint | None = None  # the caller's latest (None: not streaming)
        self._setpoint_listeners: list[SetpointListener] = []
        self.setpoints_sent = 0
        self.last_sent: SentSetpoint | None = None
        self.stream_started_us: int | None = None
        self._opened = False
        self._closed = False

    @property
    def state(self) -> VehicleState:
        return self._state

    def add_setpoint_listener(self, listener: SetpointListener) -> None:
        self._setpoint_listeners.append(listener)

    def _record_sent(self, sp: Setpoint, ap_us: int | None) -> None:
        """Count ``sp`` as sent now, stamped ``ap_us``, and tell every setpoint listener."""
        self.setpoints_sent += 1
        sent = SentSetpoint(sp, self.setpoints_sent, time.monotonic(), ap_us)
        self.last_sent = sent
        for listener in self._setpoint_listeners:
            try:
                listener(sent)
            except Exception:  # a broken listener must not stop the stream
                log.exception("setpoint listener failed")

    def autopilot_time_us(self, local_s: float | None = None) -> int | None:
        return self.clock.estimate(time.monotonic() if local_s is None else local_s)

    def healthy(self) -> bool:
        """Fresh HEARTBEAT, attitude and velocity, and the autopilot clock's rate measured."""
        fresh = self._state.healthy(time.monotonic(), self.cfg.telemetry_stale_s)
        return fresh and self.clock.rate_known

    def add_attitude_sink(self, sink: AttitudeSink) -> None:
        self._sinks.append(sink)

    def _spawn(self, coro: Any, name: str) -> asyncio.Task[Any]:
        task = asyncio.get_running_loop().create_task(coro, name=f"link.{name}")
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("link task %s failed: %r", task.get_name(), task.exception())

    async def _end_tasks(self) -> None:
        """Cancel every task the link owns and give them 1 s to wind down."""
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=1.0)

    async def _request_streams(self, tolerated: type[Exception]) -> None:
        """SET_MESSAGE_INTERVAL for every stream of ``stream_rates_hz``. A ``tolerated`` error
        or a refusal is logged, not fatal: telemetry health tells later whether it matters."""
        for name, rate_hz in self.cfg.stream_rates_hz.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
            try:
                result = await self.set_message_interval(msg_id, rate_hz)
            except tolerated as exc:
                log.warning("stream %s: %s", name, exc)
                continue
            if result != mavlink.MAV_RESULT_ACCEPTED:
                log.warning("stream %s at %g Hz refused: %s", name, rate_hz, result_name(result))

    async def _wait_primed(self, min_sent: int) -> None:
        """Until ``offboard_prime_s`` (autopilot s) of setpoints, and at least ``min_sent``,
        have been streamed; gives up quietly after twice that plus 1 s (the mode request then
        tells whether the autopilot agrees)."""
        started = self.stream_started_us

        def primed() -> bool:
            now = self.autopilot_time_us()
            if started is None or now is None:
                return self.setpoints_sent >= min_sent
            enough = now - started >= self.cfg.offboard_prime_s * 1e6
            return enough and self.setpoints_sent >= min_sent

        with contextlib.suppress(TimeoutError):
            await self._wait_for(primed, self.cfg.offboard_prime_s * 2 + 1.0)

    async def _prime_offboard(self, min_sent: int) -> None:
        """:meth:`_wait_primed` on a running stream; NoSetpointError if there is none before
        or after (``stop_streaming`` meanwhile)."""
        if self._setpoint is None or not self.streaming:
            raise NoSetpointError(
                "start_offboard needs a streamed setpoint: call set_setpoint first"
            )
        await self._wait_primed(min_sent)
        if not self.streaming:
            raise NoSetpointError("setpoint streaming stopped before OFFBOARD was requested")

    async def _wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> None:
        """Wait (on received messages) until ``predicate()``; TimeoutError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                # Also re-check periodically: the predicate may depend on local time.
                async with asyncio.timeout(min(left, 0.1)):
                    await self._changed.wait()

    async def _wait_first_heartbeat(self, where: str) -> None:
        """Wait for the autopilot's first HEARTBEAT; ConnectTimeoutError naming ``where``."""
        try:
            await self._wait_for(
                lambda: self._state.last_heartbeat_local_s is not None,
                self.cfg.connect_timeout_s,
            )
        except TimeoutError:
            raise ConnectTimeoutError(
                f"no HEARTBEAT from system {self.cfg.target_system} component"
                f" {self.cfg.target_component} on {where} within"
                f" {self.cfg.connect_timeout_s:g} s"
            ) from None

    async def wait_healthy(self, timeout_s: float) -> None:
        try:
            await self._wait_for(self.healthy, timeout_s)
        except TimeoutError:
            s = self._state
            raise LinkError(
                f"telemetry not healthy within {timeout_s:g} s (heartbeat"
                f" {s.last_heartbeat_local_s is not None}, attitude"
                f" {s.last_attitude_local_s is not None}, velocity"
                f" {s.last_velocity_local_s is not None})"
            ) from None

    async def _wait_armed(self, armed: bool) -> None:
        # The ACK comes before the next HEARTBEAT: callers want the state to agree on return.
        try:
            await self._wait_for(lambda: self._state.armed is armed, self.cfg.mode_timeout_s)
        except TimeoutError:
            raise LinkError(
                f"{'arm' if armed else 'disarm'} accepted but HEARTBEAT still shows"
                f" {'disarmed' if armed else 'armed'} after {self.cfg.mode_timeout_s:g} s"
            ) from None

    async def wait_mode(self, mode: FlightMode, timeout_s: float) -> None:
        try:
            await self._wait_for(lambda: self._state.mode is mode, timeout_s)
        except TimeoutError:
            raise ModeTimeoutError(
                f"HEARTBEAT did not show {mode.value} within {timeout_s:g} s"
                f" (still {self._state.mode_label})"
            ) from None

    async def _heartbeat_after(self, local_s: float, what: str) -> None:
        """Wait for a HEARTBEAT received after ``local_s`` (monotonic s): the mode it shows
        follows a command ACKed before then. ModeTimeoutError after ``mode_timeout_s``."""
        try:
            await self._wait_for(
                lambda: (self._state.last_heartbeat_local_s or -math.inf) > local_s,
                self.cfg.mode_timeout_s,
            )
        except TimeoutError:
            raise ModeTimeoutError(
                f"no HEARTBEAT within {self.cfg.mode_timeout_s:g} s after {what}"
            ) from None

    async def hand_back(self, land: bool = False) -> FlightMode | None:
        # The last HEARTBEAT can be a period old (0.2 s at 5 Hz, 1 s at PX4's default): a
        # pilot who left OFFBOARD within it would have their mode replaced by our HOLD or
        # LAND. Decide on one the autopilot sent after now instead: the first HEARTBEAT
        # behind a message stamped now or later (one link keeps the autopilot's order), not
        # merely the next one read, which may have waited in the socket since before.
        since = time.monotonic()
        now_us = self.autopilot_time_us()
        s = self._state
        try:
            if now_us is not None:
                await self._wait_for(
                    lambda: (s.last_telemetry_us or -1) >= now_us, self.cfg.mode_timeout_s
                )
                since = s.last_telemetry_local_s or since
        except TimeoutError:
            raise ModeTimeoutError(
                f"no telemetry within {self.cfg.mode_timeout_s:g} s to hand back on"
            ) from None
        await self._heartbeat_after(since, "the hand-back was decided")
        mode = s.mode
        if mode is not FlightMode.OFFBOARD:
            log.warning("vehicle in %s, not OFFBOARD: no hand-back command", s.mode_label)
            return mode
        await (self.land() if land else self.hold())
        return None

    async def sleep_autopilot(self, seconds: float) -> None:
        """Sleep ``seconds`` of the autopilot's clock (local time if it has none yet)."""
        start = self.autopilot_time_us()
        if start is None:
            await asyncio.sleep(seconds)
            return
        target = start + seconds * 1e6
        while True:
            now = self.autopilot_time_us()
            left_s = (target - now) / 1e6 if now is not None else seconds
            if left_s <= 0:
                return
            # Short steps: the clock's rate can change under a loaded SITL.
            await asyncio.sleep(min(max(self.clock.local_delay(left_s), 0.001), 0.1))

    def _mode_changed(self, change: Any) -> None:
        log.info("mode %s", change.label)
