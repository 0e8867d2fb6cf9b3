"""The vehicle link the rest of the companion programs against, whatever the backend.

A backend (:class:`companion.link.mavlink_link.MavlinkLink` on pymavlink,
:class:`companion.link.mavsdk_link.MavsdkLink` on MAVSDK) implements :class:`VehicleLink` on
:class:`companion.link.base.TelemetryWaits`; autopilot-specific mode numbers live in a personality
(:mod:`companion.link.modes`). Every coroutine here has a timeout and raises a
:class:`~companion.link.errors.LinkError` subclass naming what failed.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass

from companion.link.modes import FlightMode
from companion.link.setpoints import Setpoint
from companion.link.state import AttitudeSink, VehicleState


@dataclass(frozen=True)
class SentSetpoint:
    """A setpoint handed to the OS: its sequence number (from 1), local monotonic send time
    (s, right after the write returned) and the autopilot time (us) it was stamped with."""

    setpoint: Setpoint
    seq: int
    local_s: float
    autopilot_us: int | None


SetpointListener = Callable[[SentSetpoint], None]
CommandHandler = Callable[[int, tuple[float, ...]], int]


class VehicleLink(abc.ABC):
    """Connection to one autopilot: telemetry in :attr:`state`, commands, setpoint stream."""

    @property
    @abc.abstractmethod
    def state(self) -> VehicleState:
        """The live vehicle state (updated in place as telemetry arrives)."""

    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the link, wait for the autopilot's HEARTBEAT, request the streams it needs."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Stop streaming, cancel every task of the link, close the transport. Idempotent."""

    @abc.abstractmethod
    async def arm(self) -> None: ...

    @abc.abstractmethod
    async def disarm(self, force: bool = False) -> None: ...

    @abc.abstractmethod
    async def takeoff(self, altitude_m: float | None = None) -> None:
        """Take off to ``altitude_m`` above home (None: the autopilot's default)."""

    @abc.abstractmethod
    async def land(self) -> None: ...

    @abc.abstractmethod
    async def hold(self) -> None:
        """Hover in place under the autopilot's own control (PX4 AUTO.LOITER)."""

    @abc.abstractmethod
    async def hand_back(self, land: bool = False) -> FlightMode | None:
        """:meth:`hold` (or :meth:`land`) if a HEARTBEAT received from now on still shows
        OFFBOARD; else command nothing and return the mode it shows (someone else's)."""

    @abc.abstractmethod
    async def set_mode(self, mode: FlightMode, wait: bool = True) -> None:
        """Request ``mode``; with ``wait`` also wait until the HEARTBEAT shows it."""

    @abc.abstractmethod
    async def start_offboard(self) -> None:
        """Switch to offboard control; the setpoint stream must already run (set_setpoint)."""

    @abc.abstractmethod
    def set_setpoint(self, sp: Setpoint, immediate: bool = True) -> None:
        """Replace the streamed setpoint (starts the stream if it is not running); with
        ``immediate`` it is sent at once instead of at the stream's next periodic send."""

    @abc.abstractmethod
    def stop_streaming(self) -> None:
        """Stop sending setpoints at once and forget the last one."""

    @abc.abstractmethod
    def autopilot_time_us(self, local_s: float | None = None) -> int | None:
        """The autopilot clock (us since boot) at local monotonic ``local_s`` (default now)."""

    @abc.abstractmethod
    async def sleep_autopilot(self, seconds: float) -> None:
        """Sleep ``seconds`` of the autopilot's clock."""

    @abc.abstractmethod
    def healthy(self) -> bool:
        """HEARTBEAT, attitude and velocity telemetry are fresh."""

    @abc.abstractmethod
    async def wait_healthy(self, timeout_s: float) -> None: ...

    @abc.abstractmethod
    async def wait_mode(self, mode: FlightMode, timeout_s: float) -> None:
        """Return once the HEARTBEAT shows ``mode``; ModeTimeoutError otherwise."""

    @abc.abstractmethod
    def add_attitude_sink(self, sink: AttitudeSink) -> None:
        """Every attitude sample will also go to ``sink.append(time_us, q)``."""

    @abc.abstractmethod
    def add_setpoint_listener(self, listener: SetpointListener) -> None:
        """``listener(SentSetpoint)`` is called for every setpoint sent (keep it cheap)."""

    def set_command_handler(self, handler: CommandHandler) -> bool:
        """Answer COMMAND_LONG addressed to this companion (e.g. from a GCS, forwarded by the
        autopilot) with ``handler(command, params) -> MAV_RESULT``; False if the backend
        cannot receive commands."""
        return False

    @abc.abstractmethod
    def send_statustext(self, severity: int, text: str) -> None: ...

    @abc.abstractmethod
    def send_named_value_float(self, name: str, value: float) -> None: ...

    async def __aenter__(self) -> VehicleLink:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
