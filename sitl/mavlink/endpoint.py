"""The vehicle's MAVLink face: two UDP links (API and GCS; the API one on TCP too with
``--tcp-port``), the autopilot and camera components, and PX4 SIH's send-only display link
(HIL_STATE_QUATERNION of the truth, HIL_ACTUATOR_CONTROLS for its time).

``poll(t)`` handles everything that arrived (commands, setpoints, parameters, time sync) and
``publish(t)`` sends the streams that are due. Bad input never raises: it is counted per link
and per reason (``dropped``), and the vehicle keeps flying.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl.config import MavlinkConfig
from sitl.mavlink.commands import (
    ACCEPTED,
    UNSUPPORTED,
    AutopilotCommands,
    Command,
    _as_int,
)
from sitl.mavlink.params import ParamServer
from sitl.mavlink.tcp import TcpServerLink
from sitl.mavlink.telemetry import BUILDERS, MSG_ID_TO_NAME, StreamScheduler, WorldView
from sitl.mavlink.udp import UdpLink, parse_host_port

log = logging.getLogger("sitl.mavlink")

AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
CAMERA_COMPONENT = mavlink.MAV_COMP_ID_CAMERA
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
FLIGHT_SW_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # "1.16.0 release", like PX4's encoding
STATUSTEXT_LEN = 50
# The display link's clock message (HIL_ACTUATOR_CONTROLS) rate, sim Hz: PX4 SIH sends it at
# about 125 Hz; 50 keeps the SITL cheap and the truth's stamps exact (both leave in one tick).
DISPLAY_CLOCK_HZ = 50.0
# MAVLink deprecated PROTOCOL_VERSION in 2025 (PX4 and QGC are dropping it) and pymavlink 2.4.50
# no longer defines it: answered where the installed dialect still has it, else denied like
# any message this SITL does not build.
PROTOCOL_VERSION_ID: int | None = getattr(mavlink, "MAVLINK_MSG_ID_PROTOCOL_VERSION", None)
# SITL-only test hooks (documented in docs/sitl.md), so tests and the campaign can inject faults
# over MAVLink like a GCS would send any command: hide the target from the camera; cut the
# API link for a while.
CMD_SITL_HIDE_TARGET = mavlink.MAV_CMD_USER_1  # to component 100: param1 1 hide, 0 show
CMD_SITL_CUT_API_LINK = mavlink.MAV_CMD_USER_2  # to component 1: param1 seconds (sim time)


@dataclass(frozen=True)
class CameraAdvert:
    """What the camera component tells a GCS (CAMERA_INFORMATION, VIDEO_STREAM_INFORMATION)."""

    vendor: str
    model: str
    focal_length_mm: float
    sensor_size_mm: tuple[float, float]
    resolution: tuple[int, int]
    frame_rate_hz: float
    uri: str
    hfov_deg: int


def _targets_us(msg: Any, system_id: int, components: Iterable[int]) -> bool:
    ts = getattr(msg, "target_system", 0)
    tc = getattr(msg, "target_component", 0)
    return ts in (0, system_id) and (tc == 0 or tc in components)


class MavlinkEndpoint:
    """Owns the links; the simulation calls ``poll`` and ``publish`` once per tick."""

    def __init__(
        self,
        cfg: MavlinkConfig,
        instance: int,
        world: WorldView,
        params: ParamServer,
        camera: CameraAdvert | None = None,
        signing_key: bytes | None = None,
        tcp_port: int | None = None,
    ) -> None:
        self.system_id = cfg.system_id + instance
        self.world = world
        self.params = params
        self.camera = camera
        api_host, api_port = parse_host_port(cfg.api_remote)
        gcs_host, gcs_port = parse_host_port(cfg.gcs_remote)
        self.links: list[UdpLink] = []
        try:
            self.links.append(
                UdpLink(
                    "api",
                    cfg.api_local_port + instance,
                    (api_host, api_port + instance),
                    self.system_id,
                )
            )
            self.links.append(
                UdpLink("gcs", cfg.gcs_local_port + instance, (gcs_host, gcs_port), self.system_id)
            )
        except OSError:
            self.close()
            raise
        self._streams = {
            self.links[0]: StreamScheduler(cfg.rates_hz),
            self.links[1]: StreamScheduler(cfg.gcs_rates_hz),
        }
        # The display link only sends (PX4 SIH's carries nothing else), so it is neither polled
        # nor a forwarding target: it is not one of ``links``.
        self.display: UdpLink | None = None
        if cfg.display_rate_hz > 0:
            host, port = parse_host_port(cfg.display_remote)
            try:
                self.display = UdpLink(
                    "display", cfg.display_local_port + instance, (host, port + instance),
                    self.system_id,
                )  # fmt: skip
            except OSError:
                self.close()
                raise
            # As PX4 SIH: the truth without a time, and the clock (HIL_ACTUATOR_CONTROLS'
            # time_usec; PX4 sends it at about 125 Hz) first when both are due.
            self._streams[self.display] = StreamScheduler(
                {
                    "HIL_ACTUATOR_CONTROLS": DISPLAY_CLOCK_HZ,
                    "HIL_STATE_QUATERNION": cfg.display_rate_hz,
                }
            )
        # ``--tcp-port``: the API link's streams and commands served on TCP as well, the way
        # ArduPilot SITL serves SERIAL0 (sitl/mavlink/tcp.py).
        self.tcp: TcpServerLink | None = None
        if tcp_port is not None:
            try:
                port = 0 if tcp_port == 0 else tcp_port + instance  # 0: any free port
                self.tcp = TcpServerLink("tcp", port, self.system_id)
            except OSError:
                self.close()
                raise
            self.links.append(self.tcp)  # type: ignore[arg-type]
            self._streams[self.tcp] = StreamScheduler(cfg.rates_hz)  # type: ignore[index]
        if signing_key is not None:
            for link_id, link in enumerate(self.links):
                link.enable_signing(signing_key, link_id)
            if self.display is not None:
                self.display.enable_signing(signing_key, len(self.links))
        self.commands = AutopilotCommands(world.autopilot, cfg.home_alt_m, self)
        self.dropped: Counter[str] = Counter()
        self._forward = cfg.forward
        self.forwarded = 0
        self._api_cut_until = -1.0
        self._after_ack: list[tuple[Any, Any]] = []
        self._heartbeat_due = 0.0

    # --------------------------------------------------------------------- outgoing
    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT on every link, split into 50-character chunks like PX4 does."""
        log.info("STATUSTEXT %s", text)
        raw = text.encode("utf-8", errors="replace")
        chunks = [raw[i : i + STATUSTEXT_LEN] for i in range(0, max(len(raw), 1), STATUSTEXT_LEN)]
        msg_id = 0 if len(chunks) == 1 else (hash(text) & 0xFFFE) + 1
        for link in self.links:
            mav = link.tx(AUTOPILOT_COMPONENT)
            for seq, chunk in enumerate(chunks):
                mav.send(mav.statustext_encode(severity, chunk, msg_id, seq))

    def _update_cut(self, t: float) -> None:
        muted = t < self._api_cut_until
        if muted != self.links[0].muted:
            log.info("API link %s", "cut" if muted else "restored")
            self.links[0].muted = muted
        if self.tcp is not None:
            self.tcp.muted = muted  # the API link served on TCP is cut with it

    def filenos(self) -> list[int]:
        """Every socket a select() should wait on (TCP clients come and go)."""
        out: list[int] = []
        for link in self.links:
            many = getattr(link, "filenos", None)
            out.extend(many() if many is not None else [link.fileno()])
        return out

    def publish(self, t: float) -> None:
        self._update_cut(t)
        world = self.world
        for link, streams in self._streams.items():
            names = streams.due(t)
            if not names:
                continue
            mav = link.tx(AUTOPILOT_COMPONENT)
            for name in names:
                mav.send(BUILDERS[name](mav, world))
                if name == "HEARTBEAT" and self.camera is not None:
                    cam = link.tx(CAMERA_COMPONENT)
                    cam.send(
                        cam.heartbeat_encode(
                            mavlink.MAV_TYPE_CAMERA,
                            mavlink.MAV_AUTOPILOT_INVALID,
                            0,
                            0,
                            mavlink.MAV_STATE_ACTIVE,
                        )
                    )

    # StreamControl, used by the command handler. Replies are queued and sent after the
    # COMMAND_ACK, so a client waiting for the ACK first does not miss them.
    def send_once(self, link: UdpLink, msg_id: int) -> bool:
        mav = _Deferred(link.tx(AUTOPILOT_COMPONENT), self._after_ack)
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            mav.send(
                mav.autopilot_version_encode(
                    CAPABILITIES,
                    FLIGHT_SW_VERSION,
                    0,
                    0,
                    0,
                    [0] * 8,
                    [0] * 8,
                    [0] * 8,
                    0x26AC,
                    0x0011,
                    0x5349544C00000000 + self.system_id,
                )
            )
            return True
        if PROTOCOL_VERSION_ID is not None and msg_id == PROTOCOL_VERSION_ID:
            mav.send(mav.protocol_version_encode(200, 100, 200, [0] * 8, [0] * 8))
            return True
        name = MSG_ID_TO_NAME.get(msg_id)
        if name is None:
            return False
        mav.send(BUILDERS[name](mav, self.world))
        return True

    def set_interval(self, link: UdpLink, msg_id: int, interval_us: float) -> bool:
        name = MSG_ID_TO_NAME.get(msg_id)
        if name is None:
            return False
        self._streams[link].set_interval(name, interval_us)
        return True

    def report_interval(self, link: UdpLink, msg_id: int) -> bool:
        name = MSG_ID_TO_NAME.get(msg_id)
        if name is None:
            return False
        mav = _Deferred(link.tx(AUTOPILOT_COMPONENT), self._after_ack)
        mav.send(mav.message_interval_encode(msg_id, self._streams[link].interval_us(name)))
        return True

    # --------------------------------------------------------------------- incoming
    def poll(self, t: float) -> None:
        self._update_cut(t)
        for link in self.links:
            for msg in link.poll():
                if self._forward and not self._for_autopilot(msg):
                    self._relay(link, msg)
                try:
                    self._handle(t, link, msg)
                except Exception as exc:  # one bad message must never stop the vehicle
                    self.dropped[f"error in {msg.get_type()}"] += 1
                    log.warning("dropped %s: %s", msg.get_type(), exc)

    def _for_autopilot(self, msg: Any) -> bool:
        """Addressed to this vehicle's autopilot (or camera) only: not forwarded."""
        ts = getattr(msg, "target_system", None)
        if ts is None:
            return False  # broadcast by nature (HEARTBEAT, STATUSTEXT, NAMED_VALUE_FLOAT...)
        tc = getattr(msg, "target_component", 0)
        return ts == self.system_id and tc in (AUTOPILOT_COMPONENT, CAMERA_COMPONENT)

    def _relay(self, source: UdpLink, msg: Any) -> None:
        buf = msg.get_msgbuf()
        for link in self.links:
            if link is not source:
                link.send_raw(bytes(buf))
                self.forwarded += 1

    def _handle(self, t: float, link: UdpLink, msg: Any) -> None:
        kind = msg.get_type()
        ap = self.world.autopilot
        if kind in ("HEARTBEAT", "COMMAND_ACK", "RADIO_STATUS", "NAMED_VALUE_FLOAT", "STATUSTEXT"):
            return
        if kind == "TIMESYNC":
            if msg.tc1 == 0:
                mav = link.tx(AUTOPILOT_COMPONENT)
                mav.send(mav.timesync_encode(int(t * 1e9), msg.ts1))
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(t, link, msg)
            return
        if not _targets_us(msg, self.system_id, (AUTOPILOT_COMPONENT,)):
            self.dropped["other system"] += 1
            return
        if kind == "SET_ATTITUDE_TARGET":
            ok = ap.setpoint_attitude(
                t,
                msg.type_mask,
                tuple(msg.q),
                (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
                msg.thrust,
            )
            if not ok:
                self.dropped["rejected SET_ATTITUDE_TARGET"] += 1
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            ok = ap.setpoint_local_ned(
                t,
                msg.coordinate_frame,
                msg.type_mask,
                (msg.x, msg.y, msg.z),
                (msg.vx, msg.vy, msg.vz),
                (msg.afx, msg.afy, msg.afz),
                msg.yaw,
                msg.yaw_rate,
            )
            if not ok:
                self.dropped["rejected SET_POSITION_TARGET_LOCAL_NED"] += 1
        elif kind == "RC_CHANNELS_OVERRIDE":
            channels = tuple(int(getattr(msg, f"chan{i}_raw", 0)) for i in range(1, 9))
            if not ap.rc_override(t, channels):
                self.dropped["unhandled RC_CHANNELS_OVERRIDE"] += 1
        elif kind == "SET_MODE":
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                ap.set_custom_mode(t, msg.custom_mode)
        elif kind.startswith("PARAM_"):
            mav = link.tx(AUTOPILOT_COMPONENT)
            for reply in self.params.handle(msg, mav, self.statustext):
                mav.send(reply)
        else:
            self.dropped[f"unhandled {kind}"] += 1

    def _command(self, t: float, link: UdpLink, msg: Any) -> None:
        if msg.target_system not in (0, self.system_id):
            self.dropped["other system"] += 1
            return
        cmd = Command.from_message(msg)
        if msg.target_component in (0, AUTOPILOT_COMPONENT):
            component = AUTOPILOT_COMPONENT
        elif msg.target_component == CAMERA_COMPONENT and self.camera is not None:
            component = CAMERA_COMPONENT
        else:
            self.dropped["other component"] += 1
            return
        try:
            result = self._execute(t, link, cmd, component)
        except Exception as exc:  # a bug here must still answer: the client waits for an ACK
            log.warning("command %d failed: %r", cmd.command, exc)
            self.dropped[f"error in command {cmd.command}"] += 1
            self._after_ack.clear()
            result = mavlink.MAV_RESULT_FAILED
        mav = link.tx(component)
        mav.send(
            mav.command_ack_encode(
                cmd.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        replies, self._after_ack[:] = list(self._after_ack), []
        for sender, reply in replies:
            sender.send(reply)

    def _execute(self, t: float, link: UdpLink, cmd: Command, component: int) -> int:
        if component == CAMERA_COMPONENT:
            return self._camera_command(link, cmd)
        if cmd.command == CMD_SITL_CUT_API_LINK:
            self._api_cut_until = t + max(0.0, cmd.params[0])
            self.statustext(
                mavlink.MAV_SEVERITY_NOTICE, f"SITL: API link cut for {cmd.params[0]:g} s"
            )
            return ACCEPTED
        return self.commands.execute(t, cmd, link)

    def _camera_command(self, link: UdpLink, cmd: Command) -> int:
        if cmd.command == CMD_SITL_HIDE_TARGET:
            renderer = getattr(self.world, "renderer", None)
            if renderer is None:
                return mavlink.MAV_RESULT_DENIED
            renderer.set_hidden(cmd.params[0] == 1.0)
            return ACCEPTED
        wanted = None
        if cmd.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            wanted = _as_int(cmd.params[0])
        elif cmd.command == mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION:
            wanted = mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION
        elif cmd.command == mavlink.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION:
            wanted = mavlink.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION
        cam = self.camera
        assert cam is not None
        mav = _Deferred(link.tx(CAMERA_COMPONENT), self._after_ack)
        t_ms = int(self.world.t * 1000) & 0xFFFFFFFF
        if wanted == mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION:
            mav.send(
                mav.camera_information_encode(
                    t_ms,
                    _fixed(cam.vendor, 32),
                    _fixed(cam.model, 32),
                    1,
                    cam.focal_length_mm,
                    cam.sensor_size_mm[0],
                    cam.sensor_size_mm[1],
                    cam.resolution[0],
                    cam.resolution[1],
                    0,
                    mavlink.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM,
                    0,
                    b"",
                )
            )
            return ACCEPTED
        if wanted == mavlink.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION:
            mav.send(
                mav.video_stream_information_encode(
                    1,
                    1,
                    mavlink.VIDEO_STREAM_TYPE_RTPUDP,
                    mavlink.VIDEO_STREAM_STATUS_FLAGS_RUNNING,
                    cam.frame_rate_hz,
                    cam.resolution[0],
                    cam.resolution[1],
                    0,
                    0,
                    cam.hfov_deg,
                    b"sitl-camera",
                    cam.uri.encode()[:160],
                )
            )
            return ACCEPTED
        return UNSUPPORTED

    def counters(self) -> dict[str, Any]:
        """Everything received and refused, per link and per reason."""
        out: dict[str, Any] = {"dropped": dict(self.dropped), "forwarded": self.forwarded}
        for link in self.links:
            c = link.counters
            out[link.name] = {
                "datagrams": c.datagrams,
                "messages": c.messages,
                "bad_data": c.bad_data,
                "bad_signature": c.bad_signature,
                "reasons": dict(c.by_reason),
            }
        return out

    def close(self) -> None:
        for link in self.links:
            link.close()
        if getattr(self, "display", None) is not None:
            self.display.close()


class _Deferred:
    """A pymavlink sender whose ``send`` queues the message instead (encoders pass through)."""

    def __init__(self, mav: Any, queue: list[tuple[Any, Any]]) -> None:
        self._mav = mav
        self._queue = queue

    def __getattr__(self, name: str) -> Any:
        return getattr(self._mav, name)

    def send(self, msg: Any) -> None:
        self._queue.append((self._mav, msg))


def _fixed(text: str, n: int) -> list[int]:
    raw = list(text.encode()[:n])
    return raw + [0] * (n - len(raw))
