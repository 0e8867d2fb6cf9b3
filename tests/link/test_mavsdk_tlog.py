"""The mavsdk backend's .tlog (a logging UDP relay) and its refusal of ArduCopter.

The relay is checked on its own with plain loopback sockets carrying real MAVLink packets,
then in the path of a real MAVSDK session against the real SITL process: the .tlog it writes
must read back with pymavlink (and mavlogdump.py) with the SITL's HEARTBEATs and the
companion's setpoints in it.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from flightlib import derived_profile
from mavclient import mavlogdump
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import PROFILE, running_sitl

from companion.link import (
    FlightMode,
    LinkConfig,
    LinkConfigError,
    VelocitySetpoint,
    load_link_config,
    with_instance,
)
from companion.link.signing import enable_signing
from companion.link.tlog import TlogWriter
from companion.link.udp_relay import UdpTlogRelay, split_packets
from companion.link.url import UdpUrl
from companion.schema import ProfileError

pytest.importorskip("mavsdk")
from companion.link.mavsdk_link import MavsdkLink

SPEED = 2.0


def packets(signed: bool = False, v1: bool = False) -> list[bytes]:
    """Three packed messages (HEARTBEAT, ATTITUDE, COMMAND_LONG) as a sender emits them."""
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    if v1:
        mav.WIRE_PROTOCOL_VERSION = "1.0"
    if signed:
        enable_signing(mav, bytes(range(32)), link_id=2)
    msgs = [
        mav.heartbeat_encode(2, 12, 0, 0, 0),
        mav.attitude_encode(1234, 0.1, -0.2, 0.3, 0, 0, 0),
        mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
    ]
    return [bytes(m.pack(mav)) for m in msgs]


@pytest.mark.parametrize("kind", ["v2", "v2 signed", "v1"])
def test_split_packets_finds_every_frame_of_a_datagram(kind: str):
    frames = packets(signed=kind == "v2 signed", v1=kind == "v1")
    assert split_packets(frames[0]) == ([frames[0]], 0)
    got, skipped = split_packets(b"".join(frames))
    assert got == frames and skipped == 0
    # Garbage before and a truncated frame after: counted, never logged as a packet.
    got, skipped = split_packets(b"\x00\x01\x02" + frames[1] + frames[2][:-3])
    assert got == [frames[1]]
    assert skipped == 3 + len(frames[2]) - 3
    if kind == "v2 signed":
        assert len(frames[0]) == len(packets()[0]) + 13  # the signature is part of the frame


def _recv(sock: socket.socket, timeout_s: float = 2.0) -> tuple[bytes, Any]:
    sock.settimeout(timeout_s)
    return sock.recvfrom(4096)


def test_relay_forwards_both_ways_and_logs_every_packet(tmp_path: Path):
    """udpout flavour (the autopilot listens): a loopback socket plays the autopilot's port."""
    autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    autopilot.bind(("127.0.0.1", 0))
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # where MAVSDK would be
    tlog = tmp_path / "relay.tlog"
    hb, att, cmd = packets()

    async def scenario() -> Any:
        port = autopilot.getsockname()[1]
        relay = UdpTlogRelay(UdpUrl(False, "127.0.0.1", port), TlogWriter(tlog))
        await relay.start()
        try:
            assert relay.mavsdk_url.startswith("udpout://127.0.0.1:")
            loop = asyncio.get_running_loop()
            client.sendto(cmd + hb, ("127.0.0.1", relay.mavsdk_port))  # two frames, one datagram
            data, relay_addr = await loop.run_in_executor(None, _recv, autopilot)
            assert data == cmd + hb
            autopilot.sendto(att, relay_addr)
            data, _ = await loop.run_in_executor(None, _recv, client)
            assert data == att
            return dataclasses.replace(relay.counters)
        finally:
            relay.close()
            relay.close()  # idempotent

    try:
        counters = asyncio.run(asyncio.wait_for(scenario(), 10))
    finally:
        autopilot.close()
        client.close()
    assert counters.to_autopilot == 1 and counters.to_mavsdk == 1
    assert counters.dropped == {} and counters.skipped_bytes == 0
    mlog = mavutil.mavlink_connection(str(tlog))
    got = []
    while (msg := mlog.recv_match()) is not None:
        got.append(msg.get_type())
    assert got == ["COMMAND_LONG", "HEARTBEAT", "ATTITUDE"]


def test_mavsdk_with_arducopter_is_refused_by_the_profile(tmp_path: Path):
    path = derived_profile(tmp_path, {"link.backend": "mavsdk", "link.autopilot": "arducopter"})
    with pytest.raises(ProfileError) as info:
        load_link_config(path)
    assert info.value.key == "link.backend"
    assert "link.autopilot: arducopter" in str(info.value) and "pymavlink" in str(info.value)
    with pytest.raises(ProfileError):
        LinkConfig(backend="mavsdk", autopilot="arducopter")
    # Either alone is fine.
    assert LinkConfig(backend="mavsdk", autopilot="px4").backend == "mavsdk"
    assert LinkConfig(autopilot="arducopter").backend == "pymavlink"


def test_companion_run_exits_2_on_mavsdk_with_arducopter(tmp_path: Path):
    path = derived_profile(tmp_path, {"link.backend": "mavsdk", "link.autopilot": "arducopter"})
    proc = subprocess.run(
        [sys.executable, "-m", "companion", "run", "--profile", str(path)],
        cwd=Path(__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert "link.backend" in proc.stderr and "link.autopilot" in proc.stderr
    assert "Traceback" not in proc.stderr


def link_config(sitl: Any, **kw: Any) -> LinkConfig:
    cfg = with_instance(load_link_config(PROFILE), sitl.instance)
    return dataclasses.replace(cfg, backend="mavsdk", **kw)


@pytest.mark.integration
def test_an_ardupilot_heartbeat_is_refused_at_connect_and_nothing_is_commanded():
    """``autopilot: auto`` on the mavsdk backend: an ArduPilot HEARTBEAT ends connect()."""

    async def scenario(sitl: Any) -> tuple[MavsdkLink, str]:
        link = MavsdkLink(link_config(sitl))
        with pytest.raises(LinkConfigError) as info:
            await link.connect()
        return link, str(info.value)

    with running_sitl("--no-camera", "--autopilot", "ardupilot", speed=SPEED) as sitl:
        link, text = asyncio.run(asyncio.wait_for(scenario(sitl), 60))
        summary = sitl.stop()
    assert "link.backend" in text and "link.autopilot" in text and "pymavlink" in text
    assert link.state.last_heartbeat_local_s is not None  # it did see the vehicle
    assert not link.state.armed
    assert summary is not None


@pytest.mark.integration
def test_a_mavsdk_session_writes_a_tlog_of_both_directions(tmp_path: Path):
    """Arm, take off, fly a velocity setpoint through the relay; read the .tlog back."""
    tlog = tmp_path / "logs" / "companion.tlog"

    async def scenario(sitl: Any) -> dict[str, Any]:
        link = MavsdkLink(link_config(sitl, tlog_path=str(tlog)))
        out: dict[str, Any] = {}
        try:
            await link.connect()
            assert link.url.startswith("udpout://127.0.0.1:")  # MAVSDK talks to the relay
            await link.wait_healthy(5.0)
            await link.arm()
            await link.takeoff(2.0)
            await link.wait_mode(FlightMode.TAKEOFF, 5.0)
            await link.wait_mode(FlightMode.HOLD, 30.0)
            link.set_setpoint(VelocitySetpoint((0.5, 0.0, 0.0)))
            await link.start_offboard()
            for _ in range(15):  # 1.5 s of autopilot time, renewed like the control loop
                link.set_setpoint(VelocitySetpoint((0.5, 0.0, 0.0)))
                await link.sleep_autopilot(0.1)
            out["vn"] = link.state.velocity_ned[0]
            out["setpoints_sent"] = link.setpoints_sent
            assert link._relay is not None
            out["counters"] = link._relay.counters
            out["t_end"] = time.time()
        finally:
            await link.close()
        return out

    t_start = time.time()
    with running_sitl("--no-camera", speed=SPEED) as sitl:
        out = asyncio.run(asyncio.wait_for(scenario(sitl), 90))
        sitl.stop()
        system = sitl.system_id
    assert out["vn"] > 0.3, out  # the vehicle followed setpoints that went through the relay
    assert out["counters"].to_mavsdk > 100 and out["counters"].to_autopilot > 10

    seen: collections.Counter[tuple[str, int, int]] = collections.Counter()
    stamps = []
    mlog = mavutil.mavlink_connection(str(tlog))
    while (msg := mlog.recv_match()) is not None:
        if msg.get_type() == "BAD_DATA":
            seen[("BAD_DATA", 0, 0)] += 1
            continue
        seen[(msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent())] += 1
        stamps.append(msg._timestamp)
    assert seen[("BAD_DATA", 0, 0)] == 0
    assert seen[("HEARTBEAT", system, 1)] >= 2  # the SITL's
    assert seen[("HEARTBEAT", system, 191)] >= 1  # MAVSDK's, as the onboard computer
    setpoints = seen[("SET_POSITION_TARGET_LOCAL_NED", system, 191)]
    assert setpoints >= out["setpoints_sent"]  # ours, plus MAVSDK's own re-sends
    assert seen[("COMMAND_LONG", system, 191)] >= 2 and seen[("COMMAND_ACK", system, 1)] >= 2
    assert stamps == sorted(stamps) and t_start <= stamps[0] and stamps[-1] <= out["t_end"] + 5

    text = mavlogdump(tlog, "HEARTBEAT")
    if text is not None:
        assert text.count("HEARTBEAT") >= 3
