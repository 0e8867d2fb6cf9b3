"""What the companion knows about the vehicle, updated from telemetry (no I/O here).

:class:`TelemetryDecoder` applies each MAVLink message from the autopilot to one
:class:`VehicleState`; the link owns both and feeds it every accepted message with its local
receive time (monotonic s). Times called ``*_us`` are on the autopilot's clock (us since its
boot); times called ``*_local_s`` are the companion's ``time.monotonic()``.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink

from companion.link.clock import AutopilotClock
from companion.link.gcs import statustext_bytes
from companion.link.modes import AutopilotModes, FlightMode
from companion.link.setpoints import quat_from_euler

STATUSTEXT_CHUNK = 50
BOOT_US_LIMIT = 10**14  # a time_usec beyond ~3 years is UNIX time, not time since boot
# Streams stamped when they are sent; others (HOME_POSITION: when home was set) may be old.
LIVE_STAMPED = frozenset(
    {
        "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
        "SYSTEM_TIME", "ODOMETRY", "HIGHRES_IMU", "SCALED_IMU", "ATTITUDE_TARGET",
        "POSITION_TARGET_LOCAL_NED", "ALTITUDE",
    }
)  # fmt: skip


class AttitudeSink(Protocol):
    """Anything taking attitude samples, e.g. ``companion.vision.attitude.AttitudeHistory``."""

    def append(self, time_us: int, q: tuple[float, float, float, float]) -> Any: ...


@dataclass(frozen=True)
class AttitudeSample:
    """Attitude ``q`` (w, x, y, z; body FRD -> NED) at autopilot time ``time_us``."""

    time_us: int
    q: tuple[float, float, float, float]


@dataclass(frozen=True)
class StatusText:
    severity: int
    text: str
    local_s: float


@dataclass(frozen=True)
class ModeChange:
    """The HEARTBEAT showed ``mode`` (``label`` in the autopilot's words) from ``local_s`` on."""

    mode: FlightMode
    label: str
    custom_mode: int
    local_s: float


@dataclass
class LinkCounters:
    """Messages accepted, and what was refused and why."""

    messages: int = 0
    datagrams: int = 0
    bad_data: int = 0
    bad_signature: int = 0
    ignored_sources: Counter[tuple[int, int]] = field(default_factory=Counter)
    sink_errors: int = 0
    send_errors: int = 0
    sends_without_peer: int = 0

    @property
    def ignored(self) -> int:
        """Messages from another system or component, all sources together."""
        return sum(self.ignored_sources.values())


@dataclass
class VehicleState:
    """The latest telemetry of the configured autopilot (see the module docstring for times)."""

    autopilot_type: int | None = None  # MAV_AUTOPILOT of the HEARTBEAT (12 = PX4)
    vehicle_type: int | None = None  # MAV_TYPE (2 = quadrotor)
    base_mode: int = 0
    custom_mode: int = 0
    mode: FlightMode = FlightMode.UNKNOWN
    mode_label: str = "unknown"
    armed: bool = False
    system_status: int = 0
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    attitude: AttitudeSample | None = None
    attitude_samples: deque[AttitudeSample] = field(default_factory=lambda: deque(maxlen=512))
    velocity_ned: tuple[float, float, float] | None = None  # m/s, NED
    position_ned: tuple[float, float, float] | None = None  # m, NED from the local origin
    velocity_time_us: int | None = None
    # (time us, v NED m/s): what the frame's age is bridged with (companion.servo.odometry)
    velocity_samples: deque[tuple[int, tuple[float, float, float]]] = field(
        default_factory=lambda: deque(maxlen=256)
    )
    home_amsl_m: float | None = None  # home altitude above mean sea level (m)
    last_heartbeat_local_s: float | None = None
    last_telemetry_local_s: float | None = None
    last_telemetry_us: int | None = None
    last_attitude_local_s: float | None = None
    last_velocity_local_s: float | None = None
    statustexts: deque[StatusText] = field(default_factory=lambda: deque(maxlen=100))
    mode_changes: deque[ModeChange] = field(default_factory=lambda: deque(maxlen=100))
    counters: LinkCounters = field(default_factory=LinkCounters)

    def record_velocity(
        self, v_ned: tuple[float, float, float], time_us: int | None, local_s: float
    ) -> None:
        """A velocity estimate (m/s, NED) stamped ``time_us`` (autopilot clock; None if the
        message carried none) received at ``local_s``."""
        self.velocity_ned = v_ned
        self.velocity_time_us = time_us
        self.last_velocity_local_s = local_s
        if time_us is not None and (
            not self.velocity_samples or time_us > self.velocity_samples[-1][0]
        ):
            self.velocity_samples.append((time_us, v_ned))

    @property
    def in_air(self) -> bool:
        return self.landed_state in (
            mavlink.MAV_LANDED_STATE_IN_AIR,
            mavlink.MAV_LANDED_STATE_TAKEOFF,
            mavlink.MAV_LANDED_STATE_LANDING,
        )

    def healthy(self, now_local_s: float, stale_s: float) -> bool:
        """HEARTBEAT, attitude and velocity all received within ``stale_s`` local seconds."""
        times = (
            self.last_heartbeat_local_s,
            self.last_attitude_local_s,
            self.last_velocity_local_s,
        )
        # HEARTBEAT is 1 Hz: allow it a full period more than the fast streams.
        limits = (stale_s + 1.5, stale_s, stale_s)
        return all(
            t is not None and now_local_s - t <= lim for t, lim in zip(times, limits, strict=True)
        )


class TelemetryDecoder:
    """Applies messages from the autopilot to a :class:`VehicleState` and the clock."""

    def __init__(
        self,
        state: VehicleState,
        clock: AutopilotClock,
        modes: AutopilotModes,
        attitude_sinks: list[AttitudeSink] | None = None,
        on_mode_change: Callable[[ModeChange], None] | None = None,
    ) -> None:
        self.state = state
        self.clock = clock
        self.modes = modes
        self.attitude_sinks = attitude_sinks if attitude_sinks is not None else []
        self.on_mode_change = on_mode_change
        self._chunks: dict[int, list[bytes]] = {}

    def handle(self, msg: Any, local_s: float) -> None:
        """Apply one message from the autopilot received at ``local_s`` (monotonic s)."""
        kind = msg.get_type()
        handler = getattr(self, f"_on_{kind.lower()}", None)
        stamp = _stamp_us(msg)
        if stamp is not None:
            self.clock.add_stamp(local_s, stamp)
            self.state.last_telemetry_us = stamp
        self.state.last_telemetry_local_s = local_s
        if handler is not None:
            handler(msg, local_s, stamp)

    def _on_heartbeat(self, msg: Any, local_s: float, _stamp: int | None) -> None:
        s = self.state
        s.last_heartbeat_local_s = local_s
        s.autopilot_type = int(msg.autopilot)
        s.vehicle_type = int(msg.type)
        s.base_mode = int(msg.base_mode)
        s.system_status = int(msg.system_status)
        s.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        custom = int(msg.custom_mode)
        first = s.mode is FlightMode.UNKNOWN
        if first or custom != s.custom_mode:
            s.custom_mode = custom
            s.mode = self.modes.decode(custom)
            s.mode_label = self.modes.label(custom)
            change = ModeChange(s.mode, s.mode_label, custom, local_s)
            s.mode_changes.append(change)
            if self.on_mode_change is not None:
                self.on_mode_change(change)

    def _push_attitude(self, time_us: int, q: tuple[float, float, float, float], local_s: float):
        s = self.state
        if s.attitude is not None and time_us <= s.attitude.time_us:
            return  # ATTITUDE and ATTITUDE_QUATERNION of one instant, or a late datagram
        sample = AttitudeSample(time_us, q)
        s.attitude = sample
        s.attitude_samples.append(sample)
        s.last_attitude_local_s = local_s
        for sink in self.attitude_sinks:
            try:
                sink.append(time_us, q)
            except (ValueError, TypeError):
                s.counters.sink_errors += 1

    def _on_attitude_quaternion(self, msg: Any, local_s: float, stamp: int | None) -> None:
        q = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
        norm = math.sqrt(sum(c * c for c in q))
        if stamp is None or not math.isfinite(norm) or norm < 0.5:
            return
        self._push_attitude(stamp, tuple(c / norm for c in q), local_s)  # type: ignore[arg-type]

    def _on_attitude(self, msg: Any, local_s: float, stamp: int | None) -> None:
        angles = (float(msg.roll), float(msg.pitch), float(msg.yaw))
        if stamp is None or not all(math.isfinite(a) for a in angles):
            return
        self._push_attitude(stamp, quat_from_euler(*angles), local_s)

    def _on_local_position_ned(self, msg: Any, local_s: float, stamp: int | None) -> None:
        v = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not all(math.isfinite(c) for c in v):
            return
        self.state.position_ned = (float(msg.x), float(msg.y), float(msg.z))
        self.state.record_velocity(v, stamp, local_s)

    def _on_extended_sys_state(self, msg: Any, _local_s: float, _stamp: int | None) -> None:
        self.state.landed_state = int(msg.landed_state)

    def _on_home_position(self, msg: Any, _local_s: float, _stamp: int | None) -> None:
        self.state.home_amsl_m = float(msg.altitude) / 1000.0

    def _on_statustext(self, msg: Any, local_s: float, _stamp: int | None) -> None:
        raw = statustext_bytes(msg)
        chunk_id = int(getattr(msg, "id", 0) or 0)
        if chunk_id:
            parts = self._chunks.setdefault(chunk_id, [])
            parts.append(raw)
            if len(raw) >= STATUSTEXT_CHUNK and len(parts) < 20:
                return  # more chunks follow
            raw = b"".join(self._chunks.pop(chunk_id))
        text = raw.decode("utf-8", errors="replace")
        self.state.statustexts.append(StatusText(int(msg.severity), text, local_s))


def _stamp_us(msg: Any) -> int | None:
    """The autopilot boot time (us) at which a live stream's message was sent, if any."""
    kind = msg.get_type()
    if kind == "TIMESYNC":
        if msg.tc1 == 0 and msg.ts1 > 0:
            return int(msg.ts1) // 1000  # the autopilot's own request carries its clock (ns)
        return None
    if kind not in LIVE_STAMPED:
        return None
    t_ms = getattr(msg, "time_boot_ms", None)
    if t_ms is not None:
        return int(t_ms) * 1000
    t_us = getattr(msg, "time_usec", None)
    if t_us is not None and 0 < int(t_us) < BOOT_US_LIMIT:
        return int(t_us)
    return None
