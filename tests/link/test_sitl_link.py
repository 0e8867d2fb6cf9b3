"""The companion's pymavlink link against the real SITL process over UDP on loopback.

The SITL runs at 5x real time: everything the link paces or stamps must follow the autopilot's
clock, not the wall clock.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math
import random
import socket
import statistics
import time

import pytest
from mavclient import PX4_POSCTL, gcs_connection, mavlogdump
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import PROFILE, running_sitl

from companion.link import (
    AttitudeSetpoint,
    CommandTimeoutError,
    ConnectTimeoutError,
    FlightMode,
    LinkClosedError,
    LinkConfig,
    MavlinkLink,
    NoSetpointError,
    SentSetpoint,
    VelocitySetpoint,
    load_link_config,
    with_instance,
)
from companion.link.factory import make_link
from companion.link.setpoints import quat_from_euler
from companion.vision.attitude import AttitudeHistory

pytestmark = pytest.mark.integration
SPEED = 5.0
HOVER_THRUST = 1.2 * 9.8 / (4 * 5.88)  # the SITL quadrotor's hover thrust (0.5)


def link_config(sitl, **kw) -> LinkConfig:
    """The profile's ``link:`` section for this SITL instance, with test overrides."""
    return dataclasses.replace(with_instance(load_link_config(PROFILE), sitl.instance), **kw)


def run(coro, timeout: float = 60.0):
    async def bounded():
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


# These read the vehicle's pose back through the telemetry against the scenario's: the
# autopilot reports the truth (plus white noise) here, not an estimate with an EKF's errors.
TRUTH_TELEMETRY = ("--set", "estimator.enabled=false")


@pytest.fixture(scope="module")
def hover():
    """A SITL hovering at the paper's start pose without disturbance, for read-only tests."""
    with running_sitl(
        "--no-camera",
        "--set",
        "scenarios.paper.disturbance.type=none",
        *TRUTH_TELEMETRY,
        scenario="paper",
        speed=SPEED,
    ) as sitl:
        yield sitl


def test_telemetry_fills_the_attitude_history_on_the_autopilot_clock(hover):
    history = AttitudeHistory(history_us=2_000_000)

    async def scenario():
        link = MavlinkLink(link_config(hover), attitude_sinks=[history])
        try:
            await link.connect()
            await link.wait_healthy(5.0)
            s = link.state
            assert s.autopilot_type == mavlink.MAV_AUTOPILOT_PX4
            assert s.vehicle_type == mavlink.MAV_TYPE_QUADROTOR
            assert s.armed and s.mode is FlightMode.HOLD and s.mode_label == "AUTO.LOITER"
            assert s.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR and s.in_air
            assert s.position_ned[2] == pytest.approx(-3.0, abs=0.1)
            assert max(abs(v) for v in s.velocity_ned) < 0.1
            # Heading of the paper scenario: yaw -0.174 rad.
            w, x, y, z = s.attitude.q
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            assert yaw == pytest.approx(-0.174, abs=0.01)

            t0_wall, t0_ap = time.monotonic(), s.attitude.time_us
            await asyncio.sleep(1.5)
            wall = time.monotonic() - t0_wall
            ap = (s.attitude.time_us - t0_ap) / 1e6
            return wall, ap, link.clock.rate, dict(s.counters.ignored_sources)
        finally:
            await link.close()

    wall, ap, rate, ignored = run(scenario())
    # The stamps advance 5x faster than the wall clock (allow a loaded 2-core machine).
    assert 3.5 < ap / wall < 5.5
    assert rate == pytest.approx(ap / wall, rel=0.1)
    oldest, newest = history.span_us
    assert newest - oldest >= 1_900_000  # two autopilot seconds kept, in 0.4 wall seconds
    assert len(history) >= 80  # ATTITUDE_QUATERNION at 50 Hz of autopilot time
    assert abs(history.at(newest - 500_000)[0]) > 0.99  # level at yaw -0.174: w = 0.996
    assert ignored == {}  # nobody else on this link


def test_autopilot_clock_estimate_tracks_the_telemetry_stamps(hover):
    async def scenario():
        link = MavlinkLink(link_config(hover, timesync_rate_hz=2.0))
        errors_us: list[int] = []
        original = link._decoder.handle

        def predict_then_handle(msg, local_s):
            if msg.get_type() == "ATTITUDE_QUATERNION":
                est = link.autopilot_time_us(local_s)  # before this message is known
                if est is not None and len(link.clock) > 100:
                    errors_us.append(est - msg.time_boot_ms * 1000)
            original(msg, local_s)

        link._decoder.handle = predict_then_handle
        try:
            await link.connect()
            await asyncio.sleep(2.0)
            return errors_us, link.clock.rate
        finally:
            await link.close()

    errors_us, rate = run(scenario())
    assert len(errors_us) > 200
    errors_us.sort()
    median = errors_us[len(errors_us) // 2]
    # The estimate at a message's arrival is within a few ms (autopilot time) of its stamp.
    assert abs(median) < 5_000
    # 25 ms of autopilot time is 5 ms of wall time at 5x: a loaded host's scheduling jitter
    # (15 ms failed by 1 us beside a CPU hog).
    assert errors_us[int(0.05 * len(errors_us))] > -25_000
    assert 1.3 < rate < 5.5  # the SITL's pace: 5x, or less on a loaded host


def test_messages_from_another_system_are_ignored_and_counted(hover):
    """A rogue system 200 sends HEARTBEATs claiming OFFBOARD and armed=false, and an ACK."""
    rogue = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    same_sys_other_comp = mavlink.MAVLink(None, srcSystem=hover.system_id, srcComponent=42)
    fake_hb = rogue.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 1, 6 << 16, 4
    ).pack(rogue)
    fake_ack = rogue.command_ack_encode(
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED
    ).pack(rogue)
    fake_att = same_sys_other_comp.attitude_quaternion_encode(
        10**9, 0.0, 1.0, 0.0, 0.0, 0, 0, 0
    ).pack(same_sys_other_comp)

    async def scenario():
        link = MavlinkLink(link_config(hover))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            await link.connect()
            port = link.transport.local_address[1]
            rng = random.Random(5)
            for _ in range(20):
                sock.sendto(fake_hb + fake_ack, ("127.0.0.1", port))
                sock.sendto(fake_att, ("127.0.0.1", port))
                sock.sendto(bytes(rng.randrange(256) for _ in range(40)), ("127.0.0.1", port))
                sock.sendto(fake_hb[:7], ("127.0.0.1", port))  # a truncated frame
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.3)
            s = link.state
            assert s.counters.bad_data > 0 and link.healthy()  # garbage counted, link fine
            return (
                s.counters.ignored_sources[(200, 1)],
                s.counters.ignored_sources[(hover.system_id, 42)],
                s.mode,
                s.armed,
                s.attitude.time_us,
                link.autopilot_time_us(),
                link.transport.peer,
            )
        finally:
            sock.close()
            await link.close()

    n_rogue, n_comp, mode, armed, att_us, now_us, peer = run(scenario())
    assert n_rogue == 40 and n_comp == 20
    assert mode is FlightMode.HOLD and armed  # the rogue OFFBOARD/disarmed heartbeat had no effect
    assert att_us < 10**8 and now_us < 10**8  # the rogue stamp 1e9 ms reached neither
    assert peer[1] != 0 and peer == ("127.0.0.1", 14580 + hover.instance)  # replies go to the SITL


def test_udpout_link_and_lifecycle(hover):
    """``udpout`` to the autopilot's port (it replies to the sender); close() ends every task."""

    async def scenario():
        url = f"udpout://127.0.0.1:{14580 + hover.instance}"
        link = MavlinkLink(link_config(hover, url=url, stream_rates_hz={}))
        await link.open()
        with pytest.raises(NoSetpointError):
            await link.start_offboard()  # nothing streamed yet
        await link.connect()
        await link.wait_healthy(5.0)
        result = await link.request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))  # streamed, but PX4 stays in HOLD
        await link.sleep_autopilot(0.5)
        before = link.setpoints_sent
        link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.1)))
        assert link.setpoints_sent == before + 1  # sent at once, not at the next period
        assert link.last_sent.setpoint.v_ned == (0.0, 0.0, 0.1)
        tasks = {t.get_name() for t in asyncio.all_tasks() if t.get_name().startswith("link.")}
        await link.close()
        await link.close()  # idempotent
        left = [t for t in asyncio.all_tasks() if t.get_name().startswith("link.")]
        with pytest.raises(LinkClosedError):
            link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
        return result, tasks, left, link.setpoints_sent, link.state.mode

    result, tasks, left, sent, mode = run(scenario())
    assert result == mavlink.MAV_RESULT_ACCEPTED
    assert tasks == {"link.heartbeat", "link.timesync", "link.setpoints"}
    assert left == []
    assert 9 <= sent <= 14  # 0.5 s of autopilot time at 20 Hz, and the immediate one
    assert mode is FlightMode.HOLD


def test_signed_link_refuses_an_unsigned_autopilot(hover, tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("0123456789abcdef" * 4)

    async def scenario():
        link = MavlinkLink(
            link_config(hover, signing_key_file=str(key_file), connect_timeout_s=0.5)
        )
        try:
            with pytest.raises(ConnectTimeoutError, match=f"system {hover.system_id}"):
                await link.connect()
            return link.state.counters
        finally:
            await link.close()

    counters = run(scenario())
    assert counters.messages == 0 and counters.bad_signature > 10


def test_command_to_a_dead_port_raises_a_timeout_naming_the_command():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]  # bound, never read: no ACK will come

        async def scenario():
            cfg = LinkConfig(url=f"udpout://127.0.0.1:{dead}", command_timeout_s=0.2)
            link = MavlinkLink(cfg)
            try:
                await link.open()
                t0 = time.monotonic()
                with pytest.raises(CommandTimeoutError) as info:
                    await link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, retries=2)
                return info.value, time.monotonic() - t0
            finally:
                await link.close()

        err, elapsed = run(scenario())
        # Three attempts with confirmation 0, 1, 2 reached the port.
        s.setblocking(False)
        parser = mavlink.MAVLink(None)
        confirmations = []
        while True:
            try:
                data = s.recv(65535)
            except BlockingIOError:
                break
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_LONG":
                    confirmations.append(msg.confirmation)
    assert "MAV_CMD_COMPONENT_ARM_DISARM" in str(err) and err.attempts == 3
    assert 0.55 < elapsed < 1.5
    assert confirmations == [0, 1, 2]


def test_takeoff_offboard_velocity_attitude_and_failsafe(tmp_path):
    tlog = tmp_path / "link.tlog"
    sent: list[SentSetpoint] = []

    async def scenario(sitl):
        link = MavlinkLink(link_config(sitl, tlog_path=str(tlog)))
        link.add_setpoint_listener(sent.append)
        try:
            await link.connect()
            await link.wait_healthy(5.0)
            s = link.state
            assert s.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND and not s.armed
            await link.arm()
            assert s.armed
            await link.takeoff(2.5)  # above home: param7 = HOME_POSITION altitude + 2.5 m
            # Returned on a HEARTBEAT after the ACK: never the mode the vehicle armed in.
            assert s.mode is FlightMode.TAKEOFF
            await link.wait_mode(FlightMode.HOLD, 20.0)
            await link.sleep_autopilot(1.0)
            assert s.position_ned[2] == pytest.approx(-2.5, abs=0.2) and s.in_air

            # Velocity: 1 m/s north, streamed at 20 Hz of autopilot time.
            link.set_setpoint(VelocitySetpoint((1.0, 0.0, 0.0)))
            await link.start_offboard()
            assert s.mode is FlightMode.OFFBOARD
            first = link.last_sent
            await link.sleep_autopilot(3.0)
            last = link.last_sent
            velocity = s.velocity_ned

            # Attitude: 5 deg nose down at hover thrust / cos: flies north, keeps altitude.
            pitch = math.radians(-5.0)
            q = quat_from_euler(0.0, pitch, -0.0)
            link.set_setpoint(AttitudeSetpoint(q, 0.0, HOVER_THRUST / math.cos(pitch)))
            await link.sleep_autopilot(2.0)
            w, x, y, z = s.attitude.q
            attitude_pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
            velocity_att = s.velocity_ned
            assert s.mode is FlightMode.OFFBOARD

            # Stop streaming: after COM_OF_LOSS_T (1 s of autopilot time) PX4 holds.
            link.stop_streaming()
            stopped_at = link.autopilot_time_us()
            count = link.setpoints_sent
            await link.wait_mode(FlightMode.HOLD, 3.0)
            change = s.mode_changes[-1]
            held_after_us = link.autopilot_time_us(change.local_s) - stopped_at
            await asyncio.sleep(0.1)
            assert link.setpoints_sent == count  # stopped at once
            texts = [t.text for t in s.statustexts]

            await link.land()
            await link.wait_mode(FlightMode.LAND, 3.0)
            return first, last, velocity, attitude_pitch, velocity_att, held_after_us, texts
        finally:
            await link.close()

    with running_sitl("--no-camera", *TRUTH_TELEMETRY, speed=SPEED) as sitl:
        first, last, velocity, att_pitch, velocity_att, held_after_us, texts = run(scenario(sitl))

    assert velocity[0] == pytest.approx(1.0, abs=0.1)
    assert abs(velocity[1]) < 0.1 and abs(velocity[2]) < 0.1
    assert att_pitch == pytest.approx(math.radians(-5.0), abs=math.radians(1.0))
    assert velocity_att[0] > 1.0 and abs(velocity_att[2]) < 0.3
    assert 0.9e6 < held_after_us < 2.3e6  # 1 s, seen at the next 1 Hz HEARTBEAT
    assert any("offboard" in t.lower() for t in texts)

    # 20 Hz of autopilot time, whatever the wall clock did.
    n = last.seq - first.seq
    rate_ap = n / ((last.autopilot_us - first.autopilot_us) / 1e6)
    rate_wall = n / (last.local_s - first.local_s)
    assert rate_ap == pytest.approx(20.0, rel=0.1)
    assert rate_wall > 3.5 * 20.0
    intervals = [b.local_s - a.local_s for a, b in itertools.pairwise(sent)]
    assert max(intervals[5:]) < 0.1  # no gap a COM_OF_LOSS_T of 1 s would notice

    # The tlog reads back with pymavlink, both directions, with increasing wall-clock stamps.
    mlog = mavutil.mavlink_connection(str(tlog))
    kinds: dict[tuple[int, str], int] = {}
    stamps = []
    while (msg := mlog.recv_match()) is not None:
        key = (msg.get_srcSystem(), msg.get_type())
        kinds[key] = kinds.get(key, 0) + 1
        stamps.append(msg._timestamp)
    sysid = sitl.system_id
    assert kinds[(sysid, "ATTITUDE_QUATERNION")] > 100
    assert kinds[(sysid, "COMMAND_ACK")] >= 4
    assert kinds[(sysid, "SET_POSITION_TARGET_LOCAL_NED")] > 50  # ours: same system, comp 191
    assert kinds[(sysid, "SET_ATTITUDE_TARGET")] > 30
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.time()) < 120
    out = mavlogdump(tlog, "COMMAND_ACK")
    if out is not None:
        assert sum(line.count("COMMAND_ACK") for line in out.splitlines()) >= 4


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_hand_back_leaves_a_vehicle_the_gcs_just_took_in_the_gcs_mode(backend):
    """The hand-back decides on a HEARTBEAT sent after it was decided, not on the last one
    read: a GCS that switched to POSCTL a moment before keeps POSCTL, no HOLD goes out. On
    MAVSDK too, whose HEARTBEAT and attitude arrive on separate streams from mavsdk_server."""
    if backend == "mavsdk":
        pytest.importorskip("mavsdk")

    async def scenario(sitl):
        link = make_link(link_config(sitl, backend=backend), hover_thrust=0.5)
        gcs = gcs_connection(sitl.instance)
        try:
            await link.connect()
            await link.wait_healthy(5.0)
            link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
            await link.start_offboard()
            handed = await link.hand_back()
            after_ours = link.state.mode
            await link.start_offboard()
            gcs.mav.command_long_send(
                sitl.system_id, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, *PX4_POSCTL, 0, 0, 0, 0
            )
            # Block the loop on purpose: the SITL switches and sends on, the link reads nothing.
            time.sleep(0.1)  # noqa: ASYNC251
            stale = link.state.mode
            found = await link.hand_back()
            await link.sleep_autopilot(1.0)
            return handed, after_ours, stale, found, link.state.mode
        finally:
            gcs.close()
            await link.close()

    with running_sitl("--no-camera", scenario="paper", speed=SPEED) as sitl:
        handed, after_ours, stale, found, mode = run(scenario(sitl))
    assert handed is None and after_ours is FlightMode.HOLD  # ours while OFFBOARD: HOLD
    assert stale is FlightMode.OFFBOARD  # what a decision on the last HEARTBEAT would see
    assert found is FlightMode.POSITION and mode is FlightMode.POSITION


def test_signing_unsigned_link_times_out_signed_link_arms(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("ibvs test passphrase\n")

    async def scenario(sitl):
        unsigned = MavlinkLink(
            link_config(sitl, command_timeout_s=0.3, command_retries=1, stream_rates_hz={})
        )
        try:
            await unsigned.connect()  # the SITL's signed HEARTBEATs are accepted unsigned-side
            with pytest.raises(CommandTimeoutError, match="ARM_DISARM"):
                await unsigned.arm()
            assert not unsigned.state.armed
        finally:
            await unsigned.close()
        signed = MavlinkLink(link_config(sitl, signing_key_file=str(key_file)))
        try:
            await signed.connect()
            await signed.arm()
            return signed.state.armed, signed.state.counters.bad_signature
        finally:
            await signed.close()

    with running_sitl("--no-camera", "--signing-key", str(key_file), speed=SPEED) as sitl:
        armed, bad_signature = run(scenario(sitl))
        summary = sitl.stop()
    assert armed and bad_signature == 0
    assert summary is not None and summary["api"]["bad_signature"] >= 2


def test_setpoint_stream_keeps_20_hz_of_autopilot_time_at_10x():
    """Nothing in the profile changes when the SITL runs at 10x: the stream follows its clock."""
    sent: list[SentSetpoint] = []

    async def scenario(sitl):
        link = MavlinkLink(link_config(sitl))
        link.add_setpoint_listener(sent.append)
        try:
            await link.connect()
            await link.wait_healthy(5.0)
            t0_wall, t0_ap = time.monotonic(), link.state.attitude.time_us
            link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
            await link.sleep_autopilot(2.0)
            link.stop_streaming()
            wall = time.monotonic() - t0_wall
            return (link.state.attitude.time_us - t0_ap) / 1e6 / wall, link.clock.rate
        finally:
            await link.close()

    with running_sitl("--no-camera", scenario="paper", speed=10.0) as sitl:
        measured_rate, estimated_rate = run(scenario(sitl))
    assert measured_rate > 5.0  # well faster than real time, whatever the machine's load
    assert estimated_rate == pytest.approx(measured_rate, rel=0.1)
    stamps = [s.autopilot_us for s in sent]
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    # The pacing: the median interval is the period of autopilot time (a wall-paced stream
    # would be 10 times longer). A stall longer than a period (5 ms of wall time here) drops
    # the ticks it covers rather than bursting them, which lowers the mean rate on a loaded
    # machine (16.5 Hz once in CI on two cores): the mean is bounded below, the gaps above.
    assert statistics.median(gaps) == pytest.approx(50_000, rel=0.1)  # us of autopilot time
    rate_ap = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e6)
    assert 15.0 < rate_ap < 22.0
    assert max(gaps) < 250_000  # 25 ms of wall time: one suite run stalled 16 ms
