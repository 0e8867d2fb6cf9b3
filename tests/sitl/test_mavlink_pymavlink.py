"""The SITL over real UDP with a plain pymavlink client, as a script on a companion would."""

from __future__ import annotations

import contextlib
import math
import random
import socket
import time

import pytest
from mavclient import (
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    MavClient,
    px4_mode,
)
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import running_sitl

pytestmark = pytest.mark.integration

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED


@pytest.fixture(scope="module")
def hover():
    """One SITL hovering at the paper's start pose (no disturbance), shared by read-only tests."""
    with running_sitl(
        "--no-camera", "--set", "scenarios.paper.disturbance.type=none", scenario="paper", speed=5.0
    ) as sitl:
        client = MavClient(sitl.api_port, sitl.system_id)
        client.wait_heartbeat()
        yield sitl, client
        client.close()


def _sim_rates(client: MavClient, sim_seconds: float) -> dict[str, float]:
    """Message rates per simulated second, measured on the vehicle's own time stamps."""
    counts: dict[str, int] = {}
    first = client.recv("ATTITUDE").time_boot_ms
    t_last = first
    while (t_last - first) / 1000.0 < sim_seconds:
        msg = client.recv(
            [
                "ATTITUDE",
                "ATTITUDE_QUATERNION",
                "LOCAL_POSITION_NED",
                "ODOMETRY",
                "HIGHRES_IMU",
                "SYS_STATUS",
                "EXTENDED_SYS_STATE",
                "HEARTBEAT",
            ]
        )
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() != 1:
            continue
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "ATTITUDE":
            t_last = msg.time_boot_ms
    span = (t_last - first) / 1000.0
    return {k: v / span for k, v in counts.items()}


def test_heartbeat_identifies_a_px4_quadrotor(hover):
    _, client = hover
    hb = client.wait_heartbeat()
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # the paper scenario is flying
    assert px4_mode(hb.custom_mode) == PX4_AUTO_LOITER
    assert hb.custom_mode == 50593792  # AUTO.LOITER as real PX4 reports it


def test_streams_at_px4_like_rates(hover):
    _, client = hover
    rates = _sim_rates(client, 4.0)
    expected = {
        "ATTITUDE": 50,
        "ATTITUDE_QUATERNION": 50,
        "HIGHRES_IMU": 50,
        "LOCAL_POSITION_NED": 30,
        "ODOMETRY": 30,
        "SYS_STATUS": 5,
        "EXTENDED_SYS_STATE": 5,
        "HEARTBEAT": 1,
    }
    for name, hz in expected.items():
        assert rates.get(name, 0.0) == pytest.approx(hz, rel=0.3), (name, rates)


def test_set_message_interval_changes_a_rate(hover):
    _, client = hover
    lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e6 / 10) == ACCEPTED
    try:
        assert _sim_rates(client, 4.0)["LOCAL_POSITION_NED"] == pytest.approx(10, rel=0.3)
        assert client.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, lpn) == ACCEPTED
        assert client.recv("MESSAGE_INTERVAL").interval_us == 100_000
    finally:
        client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0)  # back to the default


def test_heartbeat_interval_is_refused_failed_and_stays_1_hz(hover):
    # PX4 answers SET_MESSAGE_INTERVAL for HEARTBEAT with MAV_RESULT_FAILED and keeps 1 Hz.
    _, client = hover
    hb = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, hb, 1e6 / 5) == (
        mavlink.MAV_RESULT_FAILED
    )
    assert _sim_rates(client, 4.0)["HEARTBEAT"] == pytest.approx(1.0, rel=0.3)
    assert client.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, hb) == ACCEPTED
    assert client.recv("MESSAGE_INTERVAL").interval_us == 1_000_000


def test_request_message_and_unsupported_command(hover):
    _, client = hover
    assert (
        client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        == ACCEPTED
    )
    version = client.recv("AUTOPILOT_VERSION")
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert client.command(mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500) == mavlink.MAV_RESULT_UNSUPPORTED


def test_request_message_answers_each_message_or_denies_it(hover):
    """HOME_POSITION (what a takeoff to a height above home asks for) is ACKed and sent;
    PROTOCOL_VERSION (id 300, deprecated in MAVLink, gone from pymavlink 2.4.50) is answered
    only where the installed dialect still defines it, and a message the SITL does not build
    is denied: every request gets its ACK."""
    _, client = hover
    home = mavlink.MAVLINK_MSG_ID_HOME_POSITION
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, home) == ACCEPTED
    assert math.isfinite(client.recv("HOME_POSITION").altitude)
    known = hasattr(mavlink, "MAVLINK_MSG_ID_PROTOCOL_VERSION")
    want = ACCEPTED if known else mavlink.MAV_RESULT_DENIED
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 300) == want
    if known:
        assert client.recv("PROTOCOL_VERSION").version >= 200
    wind = mavlink.MAVLINK_MSG_ID_WIND_COV
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, wind) == mavlink.MAV_RESULT_DENIED


def test_time_fields_are_simulation_time(hover):
    _, client = hover
    a = client.recv("ATTITUDE")
    wall0 = time.monotonic()
    b = client.recv("ATTITUDE", cond=lambda m: m.time_boot_ms >= a.time_boot_ms + 2000)
    wall = time.monotonic() - wall0
    # The SITL runs at 5x when the host keeps up and slower when it does not (a loaded CI host
    # held 2.3x): simulation time is faster than the wall clock and never faster than 5x.
    pace = (b.time_boot_ms - a.time_boot_ms) / 1000.0 / wall
    assert 1.3 < pace < 5.0 * 1.35
    client.conn.mav.timesync_send(0, 123456789)
    reply = client.recv("TIMESYNC", cond=lambda m: m.ts1 == 123456789)
    assert abs(reply.tc1 / 1e9 - b.time_boot_ms / 1000.0) < 5.0


def test_params_read_and_write(hover):
    _, client = hover
    client.conn.mav.param_request_list_send(client.target_system, 1)
    names = set()
    first = client.recv("PARAM_VALUE")
    names.add(first.param_id)
    while len(names) < first.param_count:
        names.add(client.recv("PARAM_VALUE").param_id)
    for needed in (
        "COM_OF_LOSS_T",
        "COM_OBL_RC_ACT",
        "MIS_TAKEOFF_ALT",
        "MPC_XY_VEL_MAX",
        "MPC_Z_VEL_MAX_UP",
        "MPC_Z_VEL_MAX_DN",
    ):
        assert needed in names
    client.conn.mav.param_set_send(
        client.target_system, 1, b"MIS_TAKEOFF_ALT", 4.0, mavlink.MAV_PARAM_TYPE_REAL32
    )
    assert (
        client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value
        == 4.0
    )
    # An int32 param travels byte-wise, as PX4 sends it; a value PX4 does not know is refused.
    wire = lambda v: __import__("struct").unpack("<f", __import__("struct").pack("<i", v))[0]  # noqa: E731
    client.conn.mav.param_set_send(
        client.target_system, 1, b"COM_OBL_RC_ACT", wire(99), mavlink.MAV_PARAM_TYPE_INT32
    )
    reply = client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert reply.param_value == wire(5)


def test_commands_for_another_system_are_ignored(hover):
    sitl, client = hover
    client.conn.mav.command_long_send(
        sitl.system_id + 1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0
    )
    with pytest.raises(TimeoutError):
        client.recv("COMMAND_ACK", timeout=1.0)
    assert client.wait_heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_arming_refused_in_the_air(hover):
    _, client = hover
    assert client.arm(True) != ACCEPTED or client.wait_heartbeat().base_mode & 128
    assert client.arm(False) != ACCEPTED  # disarm in the air needs force
    assert client.wait_heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_garbage_flood_does_not_stop_the_vehicle(hover):
    sitl, client = hover
    rng = random.Random(3)
    z0 = client.recv("LOCAL_POSITION_NED").z
    good = client.conn.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(client.conn.mav)
    attack = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = ("127.0.0.1", 14580 + sitl.instance)
    for i in range(3000):
        kind = i % 4
        if kind == 0:
            data = rng.randbytes(rng.randint(1, 300))
        elif kind == 1:
            data = good[: rng.randint(1, len(good) - 1)]  # truncated
        elif kind == 2:
            data = bytearray(good)
            data[-1] ^= 0xFF  # bad CRC
            data = bytes(data)
        else:
            data = b"\xfd" + rng.randbytes(40)  # plausible start, nonsense after
        attack.sendto(data, target)
    attack.close()
    hb = client.wait_heartbeat()
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    z1 = client.recv("LOCAL_POSITION_NED").z
    assert abs(z1 - z0) < 0.2
    assert px4_mode(hb.custom_mode) == PX4_AUTO_LOITER


def test_offboard_refused_without_setpoints_then_loss_failsafe(hover):
    _, client = hover
    assert client.set_mode(PX4_OFFBOARD) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    # Stream a velocity setpoint at 20 Hz (sim), enter OFFBOARD, then stop streaming.
    t_sim = client.recv("ATTITUDE").time_boot_ms / 1000.0
    while True:
        client.send_velocity(0.0, 0.0, 0.0)
        msg = client.recv("ATTITUDE")
        if msg.time_boot_ms / 1000.0 - t_sim > 1.0:
            break
        time.sleep(0.01)
    assert client.set_mode(PX4_OFFBOARD) == ACCEPTED
    # Keep streaming until a heartbeat shows OFFBOARD: waiting for it (1 Hz) without setpoints
    # could take a whole COM_OF_LOSS_T (1 s) and trip the failsafe before it is seen.
    client.last_heartbeat = None
    t_mode = client.recv("ATTITUDE").time_boot_ms / 1000.0
    while not (hb := client.last_heartbeat) or px4_mode(hb.custom_mode) != PX4_OFFBOARD:
        client.send_velocity(0.0, 0.0, 0.0)
        assert client.recv("ATTITUDE").time_boot_ms / 1000.0 - t_mode < 3.0, "no OFFBOARD"
    last_sent = client.recv("ATTITUDE").time_boot_ms / 1000.0
    hb = client.wait_mode(PX4_AUTO_LOITER, timeout=10)
    t_switch = client.recv("ATTITUDE").time_boot_ms / 1000.0
    # The heartbeat is 1 Hz, so the switch is seen up to ~1 s (sim) after it happened.
    assert 0.9 <= t_switch - last_sent <= 2.3
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert any("ailsafe" in text for text in client.statustexts)


def test_unknown_mode_is_denied(hover):
    _, client = hover
    assert client.set_mode((9, 0)) != ACCEPTED
    assert math.isfinite(client.recv("ATTITUDE").roll)


def test_setpoint_flood_with_nan_and_absurd_values_keeps_the_vehicle_flying(hover):
    sitl, client = hover
    nan = float("nan")
    z0 = client.recv("LOCAL_POSITION_NED").z
    mav = client.conn.mav
    for i in range(2000):
        if i % 3 == 0:
            mav.set_position_target_local_ned_send(
                0, sitl.system_id, 1, 1, 0, nan, 0, 0, 1e9, -1e9, nan, 1e6, 0, 0, nan, 1e3
            )
        elif i % 3 == 1:
            mav.set_attitude_target_send(0, sitl.system_id, 1, 0, [nan, 0, 0, 0], 1e9, 0, 0, 7.0)
        else:
            mav.set_attitude_target_send(0, sitl.system_id, 1, 0, [0, 1, 0, 0], 0, 0, 0, 1.0)
    hb = client.wait_heartbeat()
    assert px4_mode(hb.custom_mode) == PX4_AUTO_LOITER  # setpoints alone never change the mode
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert abs(client.recv("LOCAL_POSITION_NED").z - z0) < 0.2


def test_messages_not_for_the_autopilot_are_forwarded_to_the_gcs(hover):
    sitl, client = hover
    from pymavlink import mavutil

    gcs = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{18570 + sitl.instance}", source_system=255, dialect="common"
    )
    try:
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)  # makes the GCS link answer this socket
        assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        deadline = time.monotonic() + 5
        seen: set[str] = set()
        while time.monotonic() < deadline and seen != {"STATUSTEXT", "NAMED_VALUE_FLOAT"}:
            client.conn.mav.statustext_send(6, b"IBVS: hello GCS")
            client.conn.mav.named_value_float_send(0, b"s1", 0.5)
            msg = gcs.recv_match(
                type=["STATUSTEXT", "NAMED_VALUE_FLOAT"], blocking=True, timeout=0.3
            )
            if msg is not None and msg.get_srcSystem() == 245:  # from the companion's side
                seen.add(msg.get_type())
        assert seen == {"STATUSTEXT", "NAMED_VALUE_FLOAT"}
    finally:
        gcs.close()


def test_the_gcs_link_of_instance_n_sends_to_14550_and_answers_on_18570_plus_n(hover):
    # As PX4: every instance's GCS link sends to 14550, so one ground station on that port
    # sees every vehicle; the GCS link's own port, 18570 + N, reaches one of them.
    sitl, _ = hover
    assert sitl.instance != 0
    gcs_port = 18570 + sitl.instance
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
        try:
            listener.bind(("127.0.0.1", 14550))
        except OSError as exc:
            pytest.skip(f"port 14550 is taken on this machine ({exc.strerror})")
        listener.settimeout(0.5)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        heartbeat = None
        deadline = time.monotonic() + 5
        while heartbeat is None and time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                data, (_, port) = listener.recvfrom(4096)
                for msg in parser.parse_buffer(data) or []:  # other SITLs may send here too
                    if port == gcs_port and msg.get_type() == "HEARTBEAT":
                        heartbeat = msg
        assert heartbeat is not None, f"no HEARTBEAT on 14550 from port {gcs_port}"
        assert heartbeat.get_srcSystem() == sitl.system_id
    from pymavlink import mavutil

    one = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port}", source_system=255)
    try:
        one.mav.heartbeat_send(6, 8, 0, 0, 0)
        msg = one.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert msg is not None and msg.get_srcSystem() == sitl.system_id
    finally:
        one.close()
