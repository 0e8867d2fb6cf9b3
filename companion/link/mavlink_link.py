"""The vehicle link on pymavlink: one parser per link, asyncio transport, tasks owned here.

:class:`MavlinkLink` owns four kinds of task, all cancelled by :meth:`MavlinkLink.close`: the
HEARTBEAT sender (1 Hz, MAV_TYPE_ONBOARD_CONTROLLER from component 191), the TIMESYNC
requester, the setpoint streamer and, per command, the ACK waits. Periodic work is paced on
the autopilot's clock (:class:`~companion.link.clock.AutopilotClock`): a SITL at ``--speed
10`` receives 20 setpoints per simulated second, as hardware does per real one. Timeouts are
local seconds. Only the configured system/component is listened to; everything else is
counted in ``state.counters.ignored_sources`` and dropped.

This module opens and closes the link, receives and dispatches, sends, and runs the HEARTBEAT
and TIMESYNC tasks; the rest of ``MavlinkLink`` is in its parts: commands and parameters
(:mod:`companion.link.mavlink_command`), flight commands and modes
(:mod:`companion.link.mavlink_flight`), the setpoint stream (:mod:`companion.link.mavlink_stream`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.link import arducopter as ac
from companion.link.common import command_name, result_name
from companion.link.config import LinkConfig
from companion.link.errors import (
    CommandTimeoutError,
    ConnectTimeoutError,
    LinkClosedError,
)
from companion.link.gcs import named_value_float_message, statustext_messages
from companion.link.interface import CommandHandler
from companion.link.mavlink_flight import FlightCommands
from companion.link.mavlink_stream import SetpointStream
from companion.link.modes import AutoModes, arducopter
from companion.link.signing import enable_signing, read_signing_key
from companion.link.state import AttitudeSink
from companion.link.tlog import TlogWriter
from companion.link.transport import Address, Transport, make_transport

# command_name and result_name were defined here before both backends shared them.
__all__ = ["MavlinkLink", "command_name", "result_name"]

log = logging.getLogger("companion.link")

TIMESYNC_PENDING = 16


class _Sink:
    """File object pymavlink packs messages into; hands each one to the link's writer."""

    def __init__(self, write: Callable[[bytes], None]) -> None:
        self.write = write


class MavlinkLink(FlightCommands, SetpointStream):
    """:class:`VehicleLink` on pymavlink (``common`` dialect) over UDP or a serial port."""

    def __init__(
        self,
        cfg: LinkConfig,
        attitude_sinks: list[AttitudeSink] | None = None,
        transport: Transport | None = None,
    ) -> None:
        super().__init__(cfg, attitude_sinks)
        self._transport = transport or make_transport(cfg.parsed_url)
        self._tx = mavlink.MAVLink(
            _Sink(self._write), srcSystem=cfg.source_system, srcComponent=cfg.own_component
        )
        self._rx = mavlink.MAVLink(
            None, srcSystem=cfg.source_system, srcComponent=cfg.own_component
        )
        self._rx.robust_parsing = True
        if cfg.signing_key_file is not None:
            key = read_signing_key(cfg.signing_key_file)
            enable_signing(self._tx, key, cfg.signing_link_id)
            enable_signing(self._rx, key, cfg.signing_link_id, cfg.accept_unsigned)
        self._tlog = TlogWriter(cfg.tlog_path) if cfg.tlog_path else None
        self._stream_task: asyncio.Task[None] | None = None
        self._command_handler: CommandHandler | None = None
        self._acks: dict[int, list[asyncio.Future[int]]] = defaultdict(list)
        self._command_locks: dict[int, asyncio.Lock] = defaultdict(asyncio.Lock)
        self._timesync_sent: dict[int, float] = {}
        self._param_waits: dict[str, list[asyncio.Future[float]]] = defaultdict(list)
        # ArduCopter: GUID_OPTIONS bit 3 confirmed set (None: not ArduCopter or not tried)
        self.thrust_is_thrust: bool | None = None
        # ArduCopter: the velocity line the current velocity setpoint is sent on, and since when
        self._line: ac.VelocityLine | None = None
        self._line_local_s = 0.0
        # ArduCopter: a GUIDED mode we asked for is on, so the setpoint kind picks the mode
        self._guided_engaged = False
        self._guided_switch: asyncio.Task[None] | None = None
        self._kick = asyncio.Event()

    # ------------------------------------------------------------------ properties
    @property
    def transport(self) -> Transport:
        return self._transport

    # ------------------------------------------------------------------ lifecycle

    async def open(self) -> None:
        """Open the transport and start the HEARTBEAT and TIMESYNC tasks (no waiting)."""
        if self._closed:
            raise LinkClosedError("link was closed")
        if self._opened:
            return
        await self._transport.open(self._received)
        self._opened = True
        self._spawn(self._heartbeat_loop(), "heartbeat")
        if self.cfg.timesync_rate_hz > 0:
            self._spawn(self._timesync_loop(), "timesync")

    async def connect(self) -> None:
        """Open, wait for the autopilot's HEARTBEAT, then request the configured streams.

        A stream the autopilot refuses is logged, not fatal (telemetry health tells later).
        """
        await self.open()
        try:
            await self._wait_first_heartbeat(str(self.cfg.url))
        except ConnectTimeoutError as exc:
            why = getattr(self._transport, "last_error", None)  # TCP: why it never connected
            if why:
                raise ConnectTimeoutError(f"{exc} (last: {why})") from None
            raise
        await self._request_streams(CommandTimeoutError)
        if arducopter(self.modes) is not None:
            await self._arducopter_thrust_as_thrust()
        log.info(
            "connected to system %d (%s, %s)",
            self.cfg.target_system,
            self.modes.name,
            self._state.mode_label,
        )

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop_streaming()
        for futs in self._acks.values():
            for fut in futs:
                if not fut.done():
                    fut.cancel()
        await self._end_tasks()
        self._transport.close()
        await self._transport.wait_closed()
        if self._tlog is not None:
            self._tlog.close()

    # ------------------------------------------------------------------ receive
    def _received(self, data: bytes, addr: Address | None) -> None:
        if self._closed:
            return  # datagrams still queued while close() winds the tasks down
        now = time.monotonic()
        counters = self._state.counters
        counters.datagrams += 1
        rx = self._rx
        if self._transport.datagram:
            # A datagram holds whole frames: never let a corrupt one poison the next.
            rx.buf = bytearray()
            rx.buf_index = 0
            rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input despite robust_parsing
            counters.bad_data += 1
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                counters.bad_data += 1
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    counters.bad_signature += 1
                continue
            try:
                self._dispatch(msg, now, addr)
            except Exception:  # one bad message must never take the receive path down
                counters.bad_data += 1
                log.exception("error handling %s", msg.get_type())

    def _dispatch(self, msg: Any, now: float, addr: Address | None) -> None:
        counters = self._state.counters
        if self._command_for_us(msg):
            counters.messages += 1
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if source != (self.cfg.target_system, self.cfg.target_component):
            counters.ignored_sources[source] += 1
            return
        counters.messages += 1
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())
        self._transport.set_peer(addr)
        kind = msg.get_type()
        if kind == "HEARTBEAT" and isinstance(self.modes, AutoModes):
            self.modes.select(int(msg.autopilot))  # before the decoder reads the mode
        if kind == "COMMAND_ACK":
            self._on_ack(msg)
        elif kind == "PARAM_VALUE":
            self._on_param_value(msg)
        elif kind == "TIMESYNC":
            self._on_timesync(msg, now)
        self._decoder.handle(msg, now)
        self._changed.set()

    def _on_timesync(self, msg: Any, now: float) -> None:
        if msg.tc1 == 0:
            # The autopilot's request: answer with our clock, as PX4's peers do.
            self._send(self._tx.timesync_encode(time.monotonic_ns(), msg.ts1))
            return
        sent = self._timesync_sent.pop(int(msg.ts1), None)
        if sent is not None:
            self.clock.add_timesync(sent, now, int(msg.tc1) / 1000.0)

    # ------------------------------------------------------------------ send
    def _write(self, buf: bytes) -> None:
        if self._transport.send(buf):
            if self._tlog is not None:
                self._tlog.write(buf)
        else:
            self._state.counters.sends_without_peer += 1

    def _send(self, msg: Any) -> None:
        if not self._opened or self._closed:
            raise LinkClosedError("link is not open")
        self._tx.send(msg)

    def _time_boot_ms(self) -> int:
        us = self.autopilot_time_us()
        return 0 if us is None else us // 1000

    async def _paced(self, rate_hz: float, step: Callable[[], None]) -> None:
        """Call ``step()`` at ``rate_hz`` of autopilot time, without drift, forever."""
        period_ap = 1.0 / rate_hz
        next_s = time.monotonic()
        while True:
            step()
            next_s += self.clock.local_delay(period_ap)
            delay = next_s - time.monotonic()
            if delay < -period_ap:
                next_s = time.monotonic()  # fell far behind (loop stalled): do not burst
            await asyncio.sleep(max(delay, 0.0))

    async def _heartbeat_loop(self) -> None:
        last_flush = time.monotonic()

        def beat() -> None:
            nonlocal last_flush
            self._send(
                self._tx.heartbeat_encode(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                    mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mavlink.MAV_STATE_ACTIVE,
                )
            )
            if self._tlog is not None and time.monotonic() - last_flush >= 1.0:
                self._tlog.flush()
                last_flush = time.monotonic()

        await self._paced(self.cfg.heartbeat_rate_hz, beat)

    async def _timesync_loop(self) -> None:
        def request() -> None:
            now = time.monotonic()
            ts1 = time.monotonic_ns()
            self._timesync_sent[ts1] = now
            while len(self._timesync_sent) > TIMESYNC_PENDING:
                self._timesync_sent.pop(next(iter(self._timesync_sent)))
            self._send(self._tx.timesync_encode(0, ts1))

        await self._paced(self.cfg.timesync_rate_hz, request)

    # ------------------------------------------------------------------ GCS helpers
    def send_statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT (MAV_SEVERITY, chunked beyond 50 bytes) to the autopilot and GCS."""
        for msg in statustext_messages(self._tx, severity, text):
            self._send(msg)

    def send_named_value_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT stamped with the autopilot's clock."""
        self._send(named_value_float_message(self._tx, self._time_boot_ms(), name, value))
