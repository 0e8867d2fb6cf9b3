"""The vehicle link on pymavlink: one parser per link, asyncio transport, tasks owned here.

:class:`MavlinkLink` owns four kinds of task, all cancelled by :meth:`MavlinkLink.close`: the
HEARTBEAT sender (1 Hz, MAV_TYPE_ONBOARD_CONTROLLER from component 191), the TIMESYNC
requester, the setpoint streamer and, per command, the ACK waits. Periodic work is paced on
the autopilot's clock (:class:`~companion.link.clock.AutopilotClock`): a SITL at ``--speed
10`` receives 20 setpoints per simulated second, as hardware does per real one. Timeouts are
local seconds. Only the configured system/component is listened to; everything else is
counted in ``state.counters.ignored_sources`` and dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.link import arducopter as ac
from companion.link.base import TelemetryWaits
from companion.link.clock import AutopilotClock
from companion.link.common import command_name, message_interval_us, result_name
from companion.link.config import LinkConfig
from companion.link.errors import (
    CommandRejectedError,
    CommandTimeoutError,
    ConnectTimeoutError,
    LinkClosedError,
    LinkError,
)
from companion.link.gcs import named_value_float_message, statustext_messages
from companion.link.interface import CommandHandler, SentSetpoint, SetpointListener
from companion.link.modes import AutoModes, FlightMode, arducopter, modes_for
from companion.link.setpoints import (
    ATTITUDE_ONLY_TYPE_MASK,
    ATTITUDE_TYPE_MASK,
    AttitudeSetpoint,
    Setpoint,
    VelocitySetpoint,
    encode_setpoint,
)
from companion.link.signing import enable_signing, read_signing_key
from companion.link.state import AttitudeSink, TelemetryDecoder, VehicleState
from companion.link.tlog import TlogWriter
from companion.link.transport import Address, Transport, make_transport

log = logging.getLogger("companion.link")

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
MAX_IN_PROGRESS_WAITS = 10  # IN_PROGRESS ACKs extend a command's wait at most this many times
TIMESYNC_PENDING = 16


class _Sink:
    """File object pymavlink packs messages into; hands each one to the link's writer."""

    def __init__(self, write: Callable[[bytes], None]) -> None:
        self.write = write


class MavlinkLink(TelemetryWaits):
    """:class:`VehicleLink` on pymavlink (``common`` dialect) over UDP or a serial port."""

    def __init__(
        self,
        cfg: LinkConfig,
        attitude_sinks: list[AttitudeSink] | None = None,
        transport: Transport | None = None,
    ) -> None:
        self.cfg = cfg
        self.modes = modes_for(cfg.autopilot, cfg.arducopter_hold)
        self.clock = AutopilotClock()
        self._state = VehicleState()
        self._sinks: list[AttitudeSink] = list(attitude_sinks or [])
        self._decoder = TelemetryDecoder(
            self._state, self.clock, self.modes, self._sinks, self._mode_changed
        )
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
        self._tasks: set[asyncio.Task[Any]] = set()
        self._stream_task: asyncio.Task[None] | None = None
        self._setpoint: Setpoint | None = None
        self._setpoint_listeners: list[SetpointListener] = []
        self._command_handler: CommandHandler | None = None
        self.setpoints_sent = 0
        self.last_sent: SentSetpoint | None = None
        self.stream_started_us: int | None = None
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
        self._changed = asyncio.Event()
        self._kick = asyncio.Event()
        self._opened = False
        self._closed = False

    # ------------------------------------------------------------------ properties
    @property
    def transport(self) -> Transport:
        return self._transport

    @property
    def streaming(self) -> bool:
        return self._stream_task is not None and not self._stream_task.done()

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

    def set_command_handler(self, handler: CommandHandler) -> bool:
        self._command_handler = handler
        return True

    def _command_for_us(self, msg: Any) -> bool:
        """COMMAND_LONG addressed to this companion (from any system: a GCS's come forwarded by
        the autopilot): answered with the handler's result, or UNSUPPORTED without one."""
        if msg.get_type() != "COMMAND_LONG":
            return False
        if (msg.target_system, msg.target_component) != (
            self.cfg.source_system,
            self.cfg.own_component,
        ):
            return False
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        handler = self._command_handler
        try:
            result = (
                handler(int(msg.command), params) if handler else mavlink.MAV_RESULT_UNSUPPORTED
            )
        except Exception:  # a handler bug must not take the link down
            log.exception("command %d handler failed", msg.command)
            result = mavlink.MAV_RESULT_FAILED
        self._send(
            self._tx.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        return True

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

    def _on_ack(self, msg: Any) -> None:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.cfg.source_system) or tc not in (0, self.cfg.own_component):
            return  # an ACK for another client's command
        for fut in self._acks.pop(int(msg.command), []):
            if not fut.done():
                fut.set_result(int(msg.result))

    def _on_param_value(self, msg: Any) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        for fut in self._param_waits.pop(name.split("\x00", 1)[0], []):
            if not fut.done():
                fut.set_result(float(msg.param_value))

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

    # ------------------------------------------------------------------ setpoints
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

    # ------------------------------------------------------------------ commands
    async def command(
        self,
        command: int,
        *params: float,
        timeout: float | None = None,  # noqa: ASYNC109 (per attempt, not for the whole call)
        retries: int | None = None,
    ) -> int:
        """COMMAND_LONG to the autopilot; the MAV_RESULT of its COMMAND_ACK.

        Each attempt waits ``timeout`` local s (config default) for the ACK matching the
        command id; a retry re-sends with ``confirmation`` incremented. IN_PROGRESS ACKs
        extend the wait. Raises :class:`CommandTimeoutError` naming the command.
        """
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG has 7 parameters, got {len(params)}")
        timeout = self.cfg.command_timeout_s if timeout is None else timeout
        retries = self.cfg.command_retries if retries is None else retries
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        loop = asyncio.get_running_loop()
        async with self._command_locks[command]:  # ACKs carry no sequence: one at a time per id
            attempts = 0
            for confirmation in range(retries + 1):
                attempts += 1
                self._send(
                    self._tx.command_long_encode(
                        self.cfg.target_system,
                        self.cfg.target_component,
                        command,
                        confirmation & 0xFF,
                        *p,
                    )
                )
                for _ in range(MAX_IN_PROGRESS_WAITS):
                    fut: asyncio.Future[int] = loop.create_future()
                    self._acks[command].append(fut)
                    try:
                        async with asyncio.timeout(timeout):
                            result = await fut
                    except TimeoutError:
                        break
                    finally:
                        with contextlib.suppress(ValueError):
                            self._acks[command].remove(fut)
                    if result != IN_PROGRESS:
                        return result
        raise CommandTimeoutError(command, command_name(command), attempts, timeout)

    async def _command_ok(self, command: int, *params: float) -> None:
        result = await self.command(command, *params)
        if result != ACCEPTED:
            raise CommandRejectedError(command, command_name(command), result, result_name(result))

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

    # ------------------------------------------------------------------ parameters
    async def get_param(self, name: str) -> float:
        """PARAM_REQUEST_READ; the value of the PARAM_VALUE answer (TimeoutError if none)."""
        return await self._param_exchange(
            name,
            lambda: self._tx.param_request_read_encode(
                self.cfg.target_system, self.cfg.target_component, name.encode(), -1
            ),
        )

    async def set_param(self, name: str, value: float, int32: bool = False) -> float:
        """PARAM_SET (ArduPilot's float encoding); the value the autopilot answers it holds."""
        kind = mavlink.MAV_PARAM_TYPE_INT32 if int32 else mavlink.MAV_PARAM_TYPE_REAL32
        return await self._param_exchange(
            name,
            lambda: self._tx.param_set_encode(
                self.cfg.target_system, self.cfg.target_component, name.encode(), value, kind
            ),
        )

    async def _param_exchange(self, name: str, encode: Callable[[], Any]) -> float:
        loop = asyncio.get_running_loop()
        for _ in range(self.cfg.command_retries + 1):
            fut: asyncio.Future[float] = loop.create_future()
            self._param_waits[name].append(fut)
            self._send(encode())
            try:
                async with asyncio.timeout(self.cfg.command_timeout_s):
                    return await fut
            except TimeoutError:
                continue
            finally:
                with contextlib.suppress(ValueError):
                    self._param_waits[name].remove(fut)
        raise TimeoutError(f"no PARAM_VALUE for {name}")

    # ------------------------------------------------------------------ ArduCopter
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

    async def request_message(self, msg_id: int) -> int:
        """MAV_CMD_REQUEST_MESSAGE: the autopilot sends ``msg_id`` once; returns MAV_RESULT."""
        return await self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(msg_id))

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL at ``rate_hz`` (autopilot clock; 0 stops the stream)."""
        interval_us = message_interval_us(rate_hz)
        return await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us)

    # ------------------------------------------------------------------ GCS helpers
    def send_statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT (MAV_SEVERITY, chunked beyond 50 bytes) to the autopilot and GCS."""
        for msg in statustext_messages(self._tx, severity, text):
            self._send(msg)

    def send_named_value_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT stamped with the autopilot's clock."""
        self._send(named_value_float_message(self._tx, self._time_boot_ms(), name, value))
