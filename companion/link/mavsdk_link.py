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

This module starts and ends MAVSDK (with the .tlog relay) and sends the GCS messages; the rest
of ``MavsdkLink`` is in its parts: telemetry (:mod:`companion.link.mavsdk_telemetry`),
setpoints and the watchdog (:mod:`companion.link.mavsdk_offboard`), commands and modes
(:mod:`companion.link.mavsdk_flight`).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import time
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.link.config import LinkConfig
from companion.link.errors import (
    CommandTimeoutError,
    ConnectTimeoutError,
    LinkClosedError,
    LinkConfigError,
    LinkError,
    ProfileMismatchError,
)
from companion.link.gcs import ascii_only, named_value_float_message, statustext_messages
from companion.link.mavsdk_flight import ActionCommands
from companion.link.mavsdk_offboard import YAW_LEAD_S, OffboardStream, euler_from_quat, level_thrust
from companion.link.mavsdk_telemetry import TelemetrySubscriptions
from companion.link.state import AttitudeSink
from companion.link.tlog import TlogWriter
from companion.link.udp_relay import UdpTlogRelay
from companion.link.url import SerialUrl, TcpUrl, UdpUrl

# The setpoint geometry moved to mavsdk_offboard; callers still import it from here.
__all__ = ["YAW_LEAD_S", "MavsdkLink", "euler_from_quat", "level_thrust", "mavsdk_url"]

log = logging.getLogger("companion.link")
sdk_log = logging.getLogger("companion.link.mavsdk")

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


class MavsdkLink(ActionCommands, OffboardStream, TelemetrySubscriptions):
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
        self.url = mavsdk_url(cfg)
        if cfg.tlog_path is not None and not isinstance(cfg.parsed_url, UdpUrl):
            log.warning("link.tlog_path %s: no .tlog on a serial mavsdk link", cfg.tlog_path)
        self._relay: UdpTlogRelay | None = None
        self._ardupilot_seen = False  # a HEARTBEAT of the autopilot named ArduPilot
        super().__init__(cfg, attitude_sinks)
        self.hover_thrust = hover_thrust
        self._encoder = mavlink.MAVLink(
            None, srcSystem=cfg.source_system, srcComponent=cfg.own_component
        )
        self._sdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._telemetry: Any = None
        self._direct: Any = None
        self._offboard: Any = None  # owned by the sender task only
        self._outbox: asyncio.Queue[Any] = asyncio.Queue(OUTBOX)
        self._sender_task: asyncio.Task[None] | None = None
        self._ops: collections.deque[tuple[str, Any]] = collections.deque()
        self._wake = asyncio.Event()
        self._setpoint_us: int | None = None  # autopilot time of the caller's latest
        self._held = False  # the watchdog replaced the caller's setpoint
        self.watchdog_holds = 0
        self.send_failures = 0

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

    def _check_open(self) -> None:
        if self._closed or not self._opened or self._system is None:
            raise LinkClosedError("link is not open")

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
