"""Profile section ``link:``: how the companion reaches its autopilot.

Rates are in Hz of the AUTOPILOT's clock (a SITL at ``--speed 10`` gets setpoints ten times
more often per wall second, so it sees 20 Hz); timeouts are local wall seconds (a dead link
has no autopilot clock to count on).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pymavlink.dialects.v20 import common as mavlink

from companion.link.errors import LinkConfigError
from companion.link.url import LinkUrl, TcpUrl, UdpUrl, offset_port, parse_url
from companion.schema import ProfileError, build, check, non_negative, positive, read_document


def _url_ok(text: str) -> bool:
    try:
        parse_url(text)
    except LinkConfigError:
        return False
    return True


def _streams_ok(rates: dict[str, float]) -> bool:
    return all(
        hasattr(mavlink, f"MAVLINK_MSG_ID_{name}") and rate >= 0 for name, rate in rates.items()
    )


def _system_id() -> dict:
    return check(lambda v: 1 <= v <= 255, "must be in 1..255")


def _default_streams() -> dict[str, float]:
    # What the link itself consumes: the mode (a HEARTBEAT at 1 Hz let a GCS takeover go
    # unseen for up to 1 s, in which the companion could still hand back with a mode
    # command of its own), attitude for the image de-rotation, velocity for the NMPC state,
    # landed state for the supervisor, home for takeoff altitudes.
    return {
        "HEARTBEAT": 5.0,
        "ATTITUDE_QUATERNION": 50.0,
        "LOCAL_POSITION_NED": 30.0,
        "EXTENDED_SYS_STATE": 5.0,
        "HOME_POSITION": 0.5,
    }


@dataclass(frozen=True)
class LinkConfig:
    """The ``link:`` section (see the module docstring for the units of rates and timeouts).

    ``url``: ``udpin://HOST:PORT``, ``udpout://HOST:PORT``, ``tcp://HOST:PORT`` (client),
    ``serial:///dev/tty...:BAUD``.
    ``target_system``/``target_component``: the autopilot; everything else is ignored.
    ``own_system``: our system id (null: the autopilot's, as an onboard computer uses);
    ``own_component``: 191 (MAV_COMP_ID_ONBOARD_COMPUTER).
    ``stream_rates_hz``: SET_MESSAGE_INTERVAL sent on connect (message name -> Hz, 0 = off).
    ``telemetry_stale_s``: telemetry older than this (local s) makes the state unhealthy.
    ``offboard_prime_s``: autopilot seconds of streamed setpoints before asking for OFFBOARD.
    ``signing_key_file``: MAVLink 2 signing key (64 hex digits, 32 raw bytes or a passphrase
    whose SHA-256 is the key); null = no signing. ``tlog_path``: telemetry log, null = none.
    ``autopilot``: ``auto`` (the personality the HEARTBEAT's autopilot field names: PX4 or
    ArduCopter), ``px4`` or ``arducopter``; with ArduCopter the pymavlink link sets
    GUID_OPTIONS bit 3 on connect so attitude thrust keeps its meaning (see mavlink_link).
    ``backend``: ``pymavlink`` or ``mavsdk`` (MAVSDK 4, which cannot sign: no signing key).
    ``watchdog_s``: autopilot seconds a setpoint may go unrenewed in OFFBOARD before the mavsdk
    backend replaces it by a hold (MAVSDK re-sends the last setpoint forever by itself).
    ``arducopter_hold``: the mode FlightMode.HOLD is on ArduCopter (after takeoff, at every
    hand-back): ``brake`` (default: BRAKE holds position and altitude whatever the RC sticks
    say) or ``loiter`` (LOITER flies the throttle stick as a climb rate: with nobody on the
    sticks and the throttle low, the vehicle descends until it lands).
    ``mavsdk_velocity_p``: the autopilot's velocity P gains (1/s; PX4 MPC_XY_VEL_P_ACC twice,
    MPC_Z_VEL_P_ACC): MAVSDK cannot send an acceleration feed-forward with a velocity, so the
    mavsdk backend adds acceleration / gain to the velocity setpoint instead.
    """

    url: str = field(default="udpin://0.0.0.0:14540", metadata=check(_url_ok, "bad link url"))
    target_system: int = field(default=1, metadata=_system_id())
    target_component: int = field(default=1, metadata=_system_id())
    own_system: int | None = field(default=None, metadata=_system_id())
    own_component: int = field(default=191, metadata=_system_id())
    autopilot: Literal["auto", "px4", "arducopter"] = "auto"
    setpoint_rate_hz: float = field(
        default=20.0, metadata=check(lambda v: v >= 20.0, "must be >= 20 (Hz, autopilot clock)")
    )
    heartbeat_rate_hz: float = field(default=1.0, metadata=positive())
    timesync_rate_hz: float = field(default=1.0, metadata=non_negative())
    command_timeout_s: float = field(default=1.0, metadata=positive())
    command_retries: int = field(default=3, metadata=non_negative())
    connect_timeout_s: float = field(default=10.0, metadata=positive())
    mode_timeout_s: float = field(default=3.0, metadata=positive())
    telemetry_stale_s: float = field(default=0.5, metadata=positive())
    offboard_prime_s: float = field(default=0.5, metadata=non_negative())
    stream_rates_hz: dict[str, float] = field(
        default_factory=_default_streams,
        metadata=check(_streams_ok, "names must be MAVLink common messages, rates >= 0"),
    )
    signing_key_file: str | None = None
    signing_link_id: int = field(default=0, metadata=check(lambda v: 0 <= v <= 255, "0..255"))
    accept_unsigned: bool = False
    tlog_path: str | None = None
    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"
    arducopter_hold: Literal["brake", "loiter"] = "brake"
    watchdog_s: float = field(default=0.3, metadata=positive())
    mavsdk_velocity_p: tuple[float, float, float] = field(
        default=(1.8, 1.8, 4.0),
        metadata=check(lambda v: all(c > 0 for c in v), "gains must be > 0 (1/s)"),
    )

    def __post_init__(self) -> None:
        if self.backend == "mavsdk" and self.signing_key_file is not None:
            raise ProfileError(
                "signing_key_file",
                "the mavsdk backend cannot sign MAVLink 2 messages (MAVSDK 4 has no signing):"
                " remove the key or use backend: pymavlink",
            )
        if self.backend == "mavsdk" and self.autopilot == "arducopter":
            raise ProfileError(
                "backend",
                "mavsdk with link.autopilot: arducopter is not supported (MAVSDK 4's"
                " offboard asks ArduCopter for GUIDED only: no attitude setpoints, GUIDED_NOGPS"
                " or GUID_OPTIONS thrust semantics); use backend: pymavlink",
            )

    @property
    def parsed_url(self) -> LinkUrl:
        return parse_url(self.url)

    @property
    def source_system(self) -> int:
        """The system id our messages carry."""
        return self.target_system if self.own_system is None else self.own_system


def with_instance(cfg: LinkConfig, n: int) -> LinkConfig:
    """A copy for ``--instance N``: UDP or TCP port + N, target (and own) system id + N.

    Matches the SITL's (and PX4 SITL's) convention that instance N is system 1+N on ports
    14540+N / 14580+N.
    """
    if n == 0:
        return cfg
    parsed = cfg.parsed_url
    url = str(offset_port(parsed, n)) if isinstance(parsed, UdpUrl | TcpUrl) else cfg.url
    own = None if cfg.own_system is None else cfg.own_system + n
    out = dataclasses.replace(cfg, url=url, target_system=cfg.target_system + n, own_system=own)
    if not 1 <= out.target_system <= 255 or (own is not None and not 1 <= own <= 255):
        raise ProfileError("link.target_system", f"instance offset {n} leaves 1..255")
    return out


def load_link_config(path: str | Path) -> LinkConfig:
    """The ``link:`` section of a YAML profile (defaults if absent); ProfileError names the key."""
    return build(LinkConfig, read_document(path).get("link"), "link")
