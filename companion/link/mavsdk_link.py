"""The vehicle link on MAVSDK 4 (``mavsdk.asyncio``): same semantics as the pymavlink backend.

Where the two backends differ, and why (measured against the bundled SITL):

- Telemetry: attitude comes from ``telemetry.subscribe_attitude_quaternion``, whose
  ``timestamp_us`` is the autopilot's ``time_boot_ms`` x 1000 (checked: 1040 ms -> 1040000 us),
  so it feeds :class:`~companion.link.clock.AutopilotClock` and the attitude sinks exactly like
  ATTITUDE_QUATERNION does on pymavlink. ``position_velocity_ned`` carries no stamp: its
  ``velocity_time_us`` is the clock's estimate at receipt. The HEARTBEAT is read raw through
  ``mavlink_direct`` (MAVSDK's ``flight_mode`` enum loses PX4's sub modes and the raw
  ``custom_mode``), and decoded by the same :class:`~companion.link.state.TelemetryDecoder`.
- Setpoints: attitude -> ``offboard.set_attitude`` (degrees, thrust 0..1; MAVSDK sends
  SET_ATTITUDE_TARGET with type_mask 7, so the yaw-rate feed-forward is lost: the yaw in the
  quaternion is still tracked). Velocity -> ``offboard.set_velocity_ned`` (type_mask 2503:
  velocity and ABSOLUTE yaw). MAVSDK's ``set_position_velocity_acceleration_ned`` sends
  type_mask 2048, which makes a NaN position a used (and, by the SITL, rejected) field, so the
  acceleration feed-forward cannot be sent: it is folded into the velocity as
  ``accel / link.mavsdk_velocity_p`` (the autopilot's velocity P then asks for that
  acceleration; without it the paper flight in velocity mode took 10-15 s instead of 5.6 s to
  converge). The yaw rate becomes a yaw target ``YAW_LEAD_S`` ahead of the current heading.
- MAVSDK re-sends the last setpoint every 50 ms of wall time by itself (so ``setpoints_sent``
  counts only ours) and never stops while OFFBOARD lasts: the watchdog here replaces a
  setpoint not renewed within ``watchdog_s`` of autopilot time by its hold setpoint
  (:func:`~companion.link.setpoints.hold_like`). ``stop_streaming`` destroys MAVSDK's Offboard
  plugin, which is the only way to end its re-sending without asking for a mode change
  (``offboard.stop()`` requests HOLD): PX4's offboard-loss failsafe then acts as on pymavlink.
- Commands go through ``action`` (arm, disarm, kill for a forced disarm, takeoff, land, hold),
  ``offboard.start`` and, for what MAVSDK has no call for (other modes, SET_MESSAGE_INTERVAL,
  STATUSTEXT, NAMED_VALUE_FLOAT), ``mavlink_direct``. MAVSDK 4 cannot sign MAVLink 2
  messages: a profile with ``signing_key_file`` is refused when it is loaded.
- Settings MAVSDK decides for itself and this backend ignores: ``setpoint_rate_hz`` (MAVSDK
  re-sends at 20 Hz of WALL time, i.e. 20/K Hz of a SITL at ``--speed K``: PX4's 2 Hz minimum
  holds up to K = 10), ``heartbeat_rate_hz`` (MAVSDK's own 1 Hz), ``timesync_rate_hz``,
  ``command_retries`` (MAVSDK retries itself; ``command_timeout_s`` still bounds each call
  locally).
- ``tlog_path``: MAVSDK gives no raw bytes of its connection, so on a UDP link the backend
  puts a relay between the autopilot and MAVSDK that logs every packet both ways
  (:mod:`companion.link.udp_relay`); on a serial link no .tlog is written (logged at start).
- ArduCopter is refused at connect (:class:`LinkConfigError` naming ``link.backend`` and
  ``link.autopilot``; a profile saying ``autopilot: arducopter`` is refused when loaded):
  MAVSDK 4's ``offboard.start`` asks ArduCopter for GUIDED only, which takes no attitude
  setpoint, it cannot set ``GUID_OPTIONS`` bit 3 (thrust semantics) or switch to GUIDED_NOGPS
  as part of OFFBOARD, and its setpoint re-sending stops when the HEARTBEAT shows no PX4
  OFFBOARD. The pymavlink backend flies ArduCopter.

Every MAVSDK call runs in an executor thread (``mavsdk.asyncio``) under a local timeout; only
the sender task touches the Offboard plugin, so it is never destroyed under a running call.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.link.base import TelemetryWaits
from companion.link.clock import AutopilotClock
from companion.link.common import command_name, message_interval_us
from companion.link.config import LinkConfig
from companion.link.errors import (
    CommandRejectedError,
    CommandTimeoutError,
    ConnectTimeoutError,
    LinkClosedError,
    LinkConfigError,
    LinkError,
    NoSetpointError,
    ProfileMismatchError,
)
from companion.link.gcs import ascii_only, named_value_float_message, statustext_messages
from companion.link.interface import SentSetpoint, SetpointListener
from companion.link.modes import AutoModes, FlightMode, modes_for
from companion.link.setpoints import AttitudeSetpoint, Setpoint, hold_like
from companion.link.state import AttitudeSink, StatusText, TelemetryDecoder, VehicleState
from companion.link.tlog import TlogWriter
from companion.link.udp_relay import UdpTlogRelay
from companion.link.url import SerialUrl, TcpUrl, UdpUrl
from companion.rotations import roll_pitch_of, yaw_of

log = logging.getLogger("companion.link")
sdk_log = logging.getLogger("companion.link.mavsdk")

# s: a velocity setpoint's yaw rate r becomes a yaw target r * YAW_LEAD_S ahead of the heading;
# PX4's yaw P (MC_YAW_P, 2.8 by default and in the SITL) turns that error into a rate of about r.
YAW_LEAD_S = 0.35
WATCHDOG_CHECKS = 4  # watchdog checks per watchdog_s
TLOG_FLUSH_S = 1.0  # local s between flushes of the relay's .tlog
OUTBOX = 64  # messages queued for mavlink_direct before new ones are dropped (logged)
ARDUCOPTER_REFUSAL = (
    "link.backend: mavsdk with link.autopilot: arducopter (an ArduPilot HEARTBEAT) is not"
    " supported: MAVSDK 4's offboard asks ArduCopter for GUIDED only (no attitude setpoints,"
    " no GUIDED_NOGPS, no GUID_OPTIONS thrust semantics); use link.backend: pymavlink"
)


def mavsdk_url(cfg: LinkConfig) -> str:
    """The profile's link URL in MAVSDK's spelling (``udpin://``, ``udpout://``, ``serial://``,
    ``tcpout://``)."""
    url = cfg.parsed_url
    if isinstance(url, UdpUrl):
        return str(url)
    if isinstance(url, SerialUrl):
        return f"serial://{url.device}:{url.baud}"
    if isinstance(url, TcpUrl):
        return f"tcpout://{url.host}:{url.port}"  # MAVSDK's TCP client (it reconnects itself)
    raise LinkConfigError(f"link url '{cfg.url}' has no MAVSDK equivalent")  # pragma: no cover


def euler_from_quat(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad (ZYX) of ``q`` (w, x, y, z; body FRD -> NED)."""
    roll, pitch = roll_pitch_of(q)
    return roll, pitch, yaw_of(q)


def level_thrust(sp: AttitudeSetpoint) -> float:
    """The thrust (0..1) that keeps ``sp``'s vertical thrust once levelled: thrust cos(tilt)."""
    roll, pitch, _ = euler_from_quat(sp.q)
    return min(1.0, max(0.0, sp.thrust * math.cos(roll) * math.cos(pitch)))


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


def _install_log_bridge() -> None:
    """MAVSDK's own log lines go to Python logging (``companion.link.mavsdk``), not stdout."""
    from mavsdk.logging import LogLevel, log_subscribe

    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.INFO,
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def bridge(level: Any, message: str, file: str | None, line: int) -> bool:
        sdk_log.log(levels.get(level, logging.INFO), "%s", message)
        return True  # suppress MAVSDK's coloured print

    log_subscribe(bridge)


class MavsdkLink(TelemetryWaits):
    """:class:`VehicleLink` on MAVSDK 4 (see the module docstring for what differs).

    ``hover_thrust`` (0..1) is the thrust of the watchdog's level hold for attitude
    setpoints; None uses the stale setpoint's own vertical thrust (:func:`level_thrust`).
    """

    def __init__(
        self,
        cfg: LinkConfig,
        attitude_sinks: list[AttitudeSink] | None = None,
        hover_thrust: float | None = None,
    ) -> None:
        if cfg.signing_key_file is not None:
            raise LinkConfigError(
                "link.signing_key_file: the mavsdk backend cannot sign MAVLink 2 (MAVSDK 4)"
            )
        self.cfg = cfg
        self.url = mavsdk_url(cfg)
        if cfg.tlog_path is not None and not isinstance(cfg.parsed_url, UdpUrl):
            log.warning("link.tlog_path %s: no .tlog on a serial mavsdk link", cfg.tlog_path)
        self._relay: UdpTlogRelay | None = None
        self._ardupilot_seen = False  # a HEARTBEAT of the autopilot named ArduPilot
        self.modes = modes_for(cfg.autopilot, cfg.arducopter_hold)
        self.clock = AutopilotClock()
        self.hover_thrust = hover_thrust
        self._state = VehicleState()
        self._sinks: list[AttitudeSink] = list(attitude_sinks or [])
        self._decoder = TelemetryDecoder(
            self._state, self.clock, self.modes, self._sinks, self._mode_changed
        )
        self._encoder = mavlink.MAVLink(
            None, srcSystem=cfg.source_system, srcComponent=cfg.own_component
        )
        self._sdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._telemetry: Any = None
        self._direct: Any = None
        self._offboard: Any = None  # owned by the sender task only
        self._tasks: set[asyncio.Task[Any]] = set()
        self._outbox: asyncio.Queue[Any] = asyncio.Queue(OUTBOX)
        self._sender_task: asyncio.Task[None] | None = None
        self._ops: collections.deque[tuple[str, Any]] = collections.deque()
        self._wake = asyncio.Event()
        self._changed = asyncio.Event()
        self._setpoint: Setpoint | None = None  # the caller's latest (None: not streaming)
        self._setpoint_us: int | None = None  # autopilot time of the caller's latest
        self._held = False  # the watchdog replaced the caller's setpoint
        self._setpoint_listeners: list[SetpointListener] = []
        self.setpoints_sent = 0
        self.last_sent: SentSetpoint | None = None
        self.stream_started_us: int | None = None
        self.watchdog_holds = 0
        self.send_failures = 0
        self._opened = False
        self._closed = False

    # ------------------------------------------------------------------ properties
    @property
    def streaming(self) -> bool:
        return self._setpoint is not None

    # ------------------------------------------------------------------ lifecycle

    async def _call(self, what: str, coro: Any, timeout_s: float | None = None) -> Any:
        """Await one MAVSDK call under a local timeout (s); CommandTimeoutError names ``what``."""
        if timeout_s is None:
            timeout_s = self.cfg.command_timeout_s * (self.cfg.command_retries + 1) + 1.0
        try:
            async with asyncio.timeout(timeout_s):
                return await coro
        except TimeoutError:
            raise CommandTimeoutError(0, what, 1, timeout_s) from None

    async def connect(self) -> None:
        """Start MAVSDK on the URL, wait for the autopilot, subscribe, request the streams.

        On failure the link is closed (MAVSDK's threads end): make a new one to retry.
        """
        if self._closed:
            raise LinkClosedError("link was closed")
        if self._opened:
            return
        try:
            await self._connect()
        except BaseException:
            await self.close()
            raise

    async def _connect(self) -> None:
        from mavsdk.asyncio import Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        _install_log_bridge()
        config = Configuration.create_manual(self.cfg.source_system, self.cfg.own_component, True)
        self._sdk = Mavsdk(config)
        self._opened = True
        await self._start_relay()
        try:
            await self._call("add_any_connection", self._sdk.add_any_connection(self.url), 5.0)
        except Exception as exc:
            raise LinkConfigError(f"MAVSDK cannot open {self.url}: {exc}") from None
        self._system = await self._find_system()
        self._action = ActionAsync(self._system)
        self._telemetry = TelemetryAsync(self._system)
        self._direct = MavlinkDirectAsync(self._system)
        self._spawn(self._heartbeats(), "heartbeat")
        self._spawn(self._attitudes(), "attitude")
        self._spawn(self._positions(), "position")
        self._spawn(self._landed_states(), "landed")
        self._spawn(self._statustexts(), "statustext")
        self._spawn(self._homes(), "home")
        self._sender_task = self._spawn(self._sender(), "setpoints")
        self._spawn(self._watchdog(), "watchdog")
        self._spawn(self._direct_sender(), "direct")
        await self._wait_first_heartbeat(str(self.url))
        if self._ardupilot_seen:
            raise ProfileMismatchError(ARDUCOPTER_REFUSAL)
        await self._request_streams(LinkError)
        log.info(
            "connected to system %d over MAVSDK (%s, %s)",
            self.cfg.target_system,
            self.modes.name,
            self._state.mode_label,
        )

    async def _start_relay(self) -> None:
        """With ``tlog_path`` on a UDP link: the logging relay, and MAVSDK connects to it."""
        url = self.cfg.parsed_url
        if self.cfg.tlog_path is None or not isinstance(url, UdpUrl):
            return
        relay = UdpTlogRelay(url, TlogWriter(self.cfg.tlog_path))
        try:
            await relay.start()
        except OSError as exc:
            relay.close()
            raise LinkConfigError(f"link.url {self.cfg.url}: relay cannot open it: {exc}") from None
        self._relay = relay
        self.url = relay.mavsdk_url
        self._spawn(self._flush_tlog(relay), "tlog")
        log.info("mavsdk via relay %s -> %s, .tlog %s", url, self.url, self.cfg.tlog_path)

    async def _flush_tlog(self, relay: UdpTlogRelay) -> None:
        while True:
            await asyncio.sleep(TLOG_FLUSH_S)
            relay.flush()

    async def _find_system(self) -> Any:
        """The MAVSDK system of ``target_system`` (first_autopilot, then the others)."""
        deadline = time.monotonic() + self.cfg.connect_timeout_s
        system = await self._sdk.first_autopilot(timeout_s=self.cfg.connect_timeout_s)
        while True:
            if system is not None and await system.get_system_id() == self.cfg.target_system:
                return system
            for other in await self._sdk.get_systems():
                mine = await other.get_system_id() == self.cfg.target_system
                if mine and await other.has_autopilot():
                    return other
            if time.monotonic() >= deadline:
                raise ConnectTimeoutError(
                    f"no autopilot with system id {self.cfg.target_system} on {self.url}"
                    f" within {self.cfg.connect_timeout_s:g} s"
                )
            await asyncio.sleep(0.1)
            system = None

    async def close(self) -> None:
        """Stop streaming, end the sender (waiting for its running call), cancel every task,
        destroy the Mavsdk object. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.stop_streaming()
        sender = self._sender_task
        if sender is not None and not sender.done():
            self._ops.append(("exit", None))
            self._wake.set()
            # As long as a MAVSDK call may take: destroying MAVSDK under it would crash.
            wait_s = self.cfg.command_timeout_s * (self.cfg.command_retries + 1) + 1.0
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait_s):
                    await asyncio.shield(sender)
        await self._end_tasks()
        if self._sdk is not None:
            self._sdk.destroy()  # destroys the plugins with it, and ends MAVSDK's threads
            self._sdk = None
        if self._relay is not None:
            self._relay.close()  # after MAVSDK: its last packets are in the log too

    # ------------------------------------------------------------------ telemetry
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

    # ------------------------------------------------------------------ setpoints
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

    # ------------------------------------------------------------------ commands
    def _check_open(self) -> None:
        if self._closed or not self._opened or self._system is None:
            raise LinkClosedError("link is not open")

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

    async def start_offboard(self) -> None:
        """OFFBOARD once ``offboard_prime_s`` (autopilot s) of setpoints have been streamed."""
        await self._prime_offboard(1)
        await self.set_mode(FlightMode.OFFBOARD)

    # ------------------------------------------------------------------ GCS helpers
    def _send_direct(self, *msgs: Any) -> None:
        """Queue MAVLink messages for ``mavlink_direct`` (fire and forget, logged); one task
        sends them in order: concurrent calls may reach the autopilot out of order, and a
        chunked STATUSTEXT whose short last chunk overtakes the others reads cut."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        self._check_open()
        for msg in msgs:
            fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
            for key, value in fields.items():
                if isinstance(value, bytes):
                    fields[key] = value.decode("ascii", errors="replace")
            name, own = msg.get_type(), self.cfg.own_component
            try:
                self._outbox.put_nowait(
                    MavlinkMessage(name, self.cfg.source_system, own, 0, 0, json.dumps(fields))
                )
            except asyncio.QueueFull:
                self.send_failures += 1
                log.warning("%s not sent: %d messages queued for MAVSDK", name, OUTBOX)

    async def _direct_sender(self) -> None:
        """Send the queued messages in their order (see :meth:`_send_direct`)."""
        while True:
            m = await self._outbox.get()
            try:
                await self._call(m.message_name, self._direct.send_message(m), 2.0)
            except Exception as exc:  # a GCS message must never take the loop down
                self.send_failures += 1
                log.warning("%s not sent: %s", m.message_name, exc)

    def send_statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT (MAV_SEVERITY, chunked beyond 50 bytes) through ``mavlink_direct``, which
        carries the text as a JSON string: non-ASCII characters go out as ``?``."""
        self._send_direct(*statustext_messages(self._encoder, severity, ascii_only(text)))

    def send_named_value_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT stamped with the autopilot's clock, through ``mavlink_direct``."""
        us = self.autopilot_time_us()
        self._send_direct(
            named_value_float_message(self._encoder, 0 if us is None else us // 1000, name, value)
        )
