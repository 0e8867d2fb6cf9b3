"""The pymavlink link's setpoint stream: the latest setpoint, re-sent at a rate of autopilot time.

:class:`SetpointStream` is one part of :class:`~companion.link.mavlink_link.MavlinkLink`. It
also shapes what goes on the wire for ArduCopter (velocity lines, the attitude-only type_mask:
see :mod:`companion.link.arducopter`) and, on every new setpoint, lets the mode switching
(:mod:`companion.link.mavlink_flight`) follow the setpoint's kind.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

from companion.link import arducopter as ac
from companion.link.base import TelemetryWaits
from companion.link.errors import LinkClosedError
from companion.link.modes import arducopter
from companion.link.setpoints import (
    ATTITUDE_ONLY_TYPE_MASK,
    ATTITUDE_TYPE_MASK,
    Setpoint,
    VelocitySetpoint,
    encode_setpoint,
)


class SetpointStream(TelemetryWaits):
    """The stream task and what it sends; ``MavlinkLink`` sets the attributes named here."""

    _tx: Any
    _send: Callable[[Any], None]
    _follow_setpoint_kind: Callable[[], None]
    _stream_task: asyncio.Task[None] | None
    _kick: asyncio.Event
    _line: ac.VelocityLine | None
    _line_local_s: float
    _guided_engaged: bool

    @property
    def streaming(self) -> bool:
        return self._stream_task is not None and not self._stream_task.done()

    def set_setpoint(self, sp: Setpoint, immediate: bool = True) -> None:
        """Replace the streamed setpoint; starts the stream if it is not running.

        With ``immediate`` the new setpoint leaves the socket now (the stream's next periodic
        send is then a full period later), so a fresh NMPC output never waits for the stream's
        phase; otherwise it goes out at the next periodic send.
        """
        if self._closed or not self._opened:
            raise LinkClosedError("link is not open")
        self._setpoint = sp
        self._start_line(sp)
        self._follow_setpoint_kind()
        if not self.streaming:
            self.stream_started_us = self.autopilot_time_us()
            self._send_setpoint()
            self._stream_task = self._spawn(self._stream_loop(), "setpoints")
        elif immediate:
            self._send_setpoint()
            self._kick.set()

    def stop_streaming(self) -> None:
        self._setpoint = None
        self._line = None
        self._guided_engaged = False
        if self._stream_task is not None:
            self._stream_task.cancel()
            self._stream_task = None
        self.stream_started_us = None

    def _elapsed_s(self, since_local_s: float, ap_us: int | None) -> float:
        """Autopilot seconds from local time ``since_local_s`` to autopilot time ``ap_us``."""
        since_us = self.autopilot_time_us(since_local_s)
        if since_us is None or ap_us is None:
            return time.monotonic() - since_local_s
        return (ap_us - since_us) / 1e6

    def _start_line(self, sp: Setpoint) -> None:
        """ArduCopter: the velocity line of a new setpoint, from where the last one is now."""
        if arducopter(self.modes) is None or not isinstance(sp, VelocitySetpoint):
            self._line = None
            return
        now = time.monotonic()
        elapsed = self._elapsed_s(self._line_local_s, self.autopilot_time_us(now))
        self._line = ac.velocity_line(sp, self._line, elapsed)
        self._line_local_s = now

    def _wire_setpoint(self, sp: Setpoint, ap_us: int | None) -> tuple[Setpoint, int]:
        """The setpoint as this autopilot must receive it, and the attitude type_mask
        (ArduCopter: see :mod:`companion.link.arducopter`; PX4: as it is, mask 3)."""
        if arducopter(self.modes) is None:
            return sp, ATTITUDE_TYPE_MASK
        if self._line is not None and isinstance(sp, VelocitySetpoint):
            elapsed = self._elapsed_s(self._line_local_s, ap_us)
            return self._line.at(elapsed), ATTITUDE_ONLY_TYPE_MASK
        return sp, ATTITUDE_ONLY_TYPE_MASK

    def _send_setpoint(self) -> None:
        sp = self._setpoint
        if sp is None:
            return
        ap_us = self.autopilot_time_us()
        wire, attitude_mask = self._wire_setpoint(sp, ap_us)
        msg = encode_setpoint(
            self._tx,
            wire,
            0 if ap_us is None else ap_us // 1000,
            self.cfg.target_system,
            self.cfg.target_component,
            attitude_mask,
        )
        self._send(msg)
        self._record_sent(sp, ap_us)

    async def _stream_loop(self) -> None:
        """Re-send the latest setpoint every period of autopilot time.

        The schedule is absolute (each due time is the last one plus a period) so loop
        latency does not lower the rate; a kick from ``set_setpoint`` (which just sent one)
        restarts it from now, and a stalled loop resumes without a burst.
        """
        period_ap = 1.0 / self.cfg.setpoint_rate_hz
        due = time.monotonic() + self.clock.local_delay(period_ap)
        # asyncio.timeout, not wait_for: Python 3.11's wait_for can swallow a cancellation that
        # races a kick; the identity check ends the loop after stop_streaming all the same.
        while self._stream_task is asyncio.current_task():
            self._kick.clear()
            wait = due - time.monotonic()
            if wait > 0:
                try:
                    async with asyncio.timeout(wait):
                        await self._kick.wait()
                except TimeoutError:
                    pass
                else:
                    due = time.monotonic() + self.clock.local_delay(period_ap)
                    continue
            self._send_setpoint()
            period = self.clock.local_delay(period_ap)
            now = time.monotonic()
            due = due + period if due + period > now - period else now + period
            await asyncio.sleep(0)  # a stalled schedule must still let others run
