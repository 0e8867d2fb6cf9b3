"""A small synchronous pymavlink client for tests: every wait has a timeout and says what it
waited for when it fails."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

PX4_OFFBOARD = (6, 0)
PX4_POSCTL = (3, 0)
PX4_AUTO_LOITER = (4, 3)
PX4_AUTO_TAKEOFF = (4, 2)
PX4_AUTO_LAND = (4, 6)


def mavlogdump(tlog: Path, message: str) -> str | None:
    """pymavlink's mavlogdump.py output for the ``message`` type of ``tlog`` (None when the
    venv has no mavlogdump.py): a second, independent reader of the .tlog."""
    dump = Path(sys.executable).parent / "mavlogdump.py"
    if not dump.exists():
        return None
    return subprocess.run(
        [sys.executable, str(dump), "--types", message, str(tlog)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout


def gcs_connection(instance: int, source_system: int = 250) -> Any:
    """A pymavlink connection to SITL instance ``instance``'s GCS link (its port 18570 + N)."""
    return mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{18570 + instance}",
        source_system=source_system,
        source_component=190,
        dialect="common",
    )


def px4_mode(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


class MavClient:
    """Listens on ``udpin:127.0.0.1:PORT`` (where the SITL's API link sends)."""

    def __init__(self, port: int, system_id: int, source_system: int = 245, **kw: Any) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}",
            source_system=source_system,
            source_component=190,
            dialect="common",
            **kw,
        )
        # A slow test must not lose the reply it waits for to a full socket buffer.
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.target_system = system_id
        self.last_heartbeat: Any = None
        self.statustexts: list[str] = []

    def close(self) -> None:
        self.conn.close()

    def recv(
        self,
        types: str | list[str],
        timeout: float = 5.0,
        cond: Callable[[Any], bool] | None = None,
    ) -> Any:
        """The next message of ``types`` from the vehicle satisfying ``cond``; raise on timeout."""
        wanted = [types] if isinstance(types, str) else list(types)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no {wanted} within {timeout} s")
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.2))
            if msg is None:
                continue
            kind = msg.get_type()
            if msg.get_srcSystem() != self.target_system:
                continue
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.last_heartbeat = msg
            elif kind == "STATUSTEXT":
                self.statustexts.append(msg.text)
            if kind in wanted and (cond is None or cond(msg)):
                return msg

    def wait_heartbeat(self, timeout: float = 10.0) -> Any:
        msg = self.recv("HEARTBEAT", timeout, cond=lambda m: m.get_srcComponent() == 1)
        # Replies go to where the SITL sends, so nothing more is needed to "connect".
        return msg

    def wait_mode(self, mode: tuple[int, int], timeout: float = 10.0) -> Any:
        return self.recv(
            "HEARTBEAT",
            timeout,
            cond=lambda m: m.get_srcComponent() == 1 and px4_mode(m.custom_mode) == mode,
        )

    def command(
        self,
        command: int,
        *params: float,
        component: int = 1,
        timeout: float = 3.0,
        attempts: int = 3,
    ) -> int:
        """COMMAND_LONG; returns the MAV_RESULT of its COMMAND_ACK. Like any MAVLink client,
        it re-sends (confirmation + 1) when no ACK comes: UDP may drop a datagram."""
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(attempts):
            self.conn.mav.command_long_send(
                self.target_system, component, command, confirmation, *p
            )
            try:
                ack = self.recv(
                    "COMMAND_ACK", timeout / attempts, cond=lambda m: m.command == command
                )
            except TimeoutError:
                continue
            return int(ack.result)
        raise TimeoutError(f"no COMMAND_ACK for command {command} after {attempts} attempts")

    def arm(self, arm: bool = True, force: bool = False) -> int:
        return self.command(
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0, 21196.0 if force else 0.0
        )

    def set_mode(self, mode: tuple[int, int]) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1.0, float(mode[0]), float(mode[1]))

    def takeoff(self, altitude_amsl: float = math.nan) -> int:
        return self.command(
            mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan, math.nan, altitude_amsl
        )

    def send_velocity(self, vn: float, ve: float, vd: float, yaw_rate: float = 0.0) -> None:
        mask = 0b0000_0101_1100_0111  # velocity and yaw rate only (1479)
        self.conn.mav.set_position_target_local_ned_send(
            0,
            self.target_system,
            1,
            mavlink.MAV_FRAME_LOCAL_NED,
            mask,
            0,
            0,
            0,
            vn,
            ve,
            vd,
            0,
            0,
            0,
            0,
            yaw_rate,
        )

    def send_attitude(
        self,
        q: tuple[float, float, float, float],
        thrust: float,
        yaw_rate: float = 0.0,
        type_mask: int = 0b0000_0011,
    ) -> None:
        """SET_ATTITUDE_TARGET; the default mask ignores roll and pitch rate (attitude + yaw
        rate + thrust, PX4's reading), 7 ignores every body rate (what ArduCopter flies)."""
        self.conn.mav.set_attitude_target_send(
            0, self.target_system, 1, type_mask, list(q), 0.0, 0.0, yaw_rate, thrust
        )

    def send_velocity_accel(
        self, v_ned: tuple[float, float, float], a_ned: tuple[float, float, float]
    ) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with velocity (m/s) and acceleration feed-forward
        (m/s^2), NED, yaw rate 0 (type mask 1031)."""
        self.conn.mav.set_position_target_local_ned_send(
            0, self.target_system, 1, mavlink.MAV_FRAME_LOCAL_NED, 1031,
            0, 0, 0, *v_ned, *a_ned, 0, 0,
        )  # fmt: skip

    def rc_throttle(self, pwm: int) -> None:
        """RC_CHANNELS_OVERRIDE of the throttle (channel 3) only; 0 releases it."""
        keep = 65535  # UINT16_MAX: leave a channel as it is
        self.conn.mav.rc_channels_override_send(
            self.target_system, 1, keep, keep, pwm, keep, keep, keep, keep, keep
        )


def reassemble_statustexts(msgs: list) -> list[str]:
    """Texts of a STATUSTEXT sequence by MAVLink 2's chunking rule (independent of the
    companion's decoder)."""
    out: list[str] = []
    pending: dict[int, dict[int, bytes]] = {}
    for m in msgs:
        raw = bytes(m._text_raw).split(b"\x00", 1)[0]
        if m.id == 0:
            out.append(raw.decode("utf-8"))
            continue
        chunks = pending.setdefault(m.id, {})
        chunks[m.chunk_seq] = raw
        if len(raw) < 50:
            joined = b"".join(chunks[k] for k in sorted(chunks))
            out.append(joined.decode("utf-8"))
            del pending[m.id]
    return out
