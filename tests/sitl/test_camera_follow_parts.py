"""`sitl camera`'s parts without processes: decoding the truth messages the bundled SITL (and
PX4 SIH, ArduPilot SITL) send, interpolation and gaps, SIM_STATE's stamping and requests, the
command line's errors."""

from __future__ import annotations

import math
import select
import socket
import time
from types import SimpleNamespace

import numpy as np
import pytest
from flightlib import PROFILE
from pymavlink.dialects.v20 import common as mavlink

from sitl.autopilot.quat import from_euler
from sitl.follow.cli import main as camera_main
from sitl.follow.link import FollowLink, parse_link_url
from sitl.follow.source import StatusTracker, TruthSource
from sitl.follow.truth import (
    Geodetic,
    TruthSample,
    from_hil_state_quaternion,
    from_sim_state,
    geodetic_to_ned,
    interpolate,
    pose_at,
    sim_state_latlon,
    slerp,
    to_local,
)
from sitl.mavlink.telemetry import (
    HomePosition,
    build_hil_state_quaternion,
    build_sim_state,
    ned_to_geodetic,
)

HOME = HomePosition(47.397742, 8.545594, 488.0)
ORIGIN = Geodetic(HOME.lat_deg, HOME.lon_deg, HOME.alt_m)
# Half a degE7 step: 5.57 mm of latitude, 3.77 mm of longitude at 47.4 deg.
HALF_STEP_N = 0.5e-7 * math.radians(1) * 6_378_137.0
HALF_STEP_E = HALF_STEP_N * math.cos(math.radians(HOME.lat_deg))


def world(t: float, position, velocity, q, rates=(0.1, -0.2, 0.3)) -> SimpleNamespace:
    vehicle = SimpleNamespace(
        position_ned=position,
        velocity_ned=velocity,
        quaternion=q,
        rates_frd=rates,
        specific_force_frd=(0.1, 0.2, -9.8),
    )
    return SimpleNamespace(t=t, vehicle=vehicle, home=HOME)


def roundtrip(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """The message as a receiver decodes it (float32 and integer fields as on the wire)."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.parse_char(msg.pack(mav))


MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


@pytest.mark.parametrize("north, east, down", [(0.0, 0.0, 0.0), (1.234, -0.987, -3.21),
                                                (-41.0, 17.5, -120.0)])  # fmt: skip
def test_geodetic_to_ned_inverts_the_sitls_projection(north, east, down) -> None:
    lat, lon, alt = ned_to_geodetic(HOME, (north, east, down))
    got = geodetic_to_ned(ORIGIN, Geodetic(lat, lon, alt))
    np.testing.assert_allclose(got, (north, east, down), atol=1e-6)


def test_hil_state_quaternion_decodes_to_the_truth_within_its_resolution() -> None:
    q = from_euler(0.1, -0.05, 2.5)
    truth = world(12.3456, (1.2345, -0.4321, -2.9876), (0.5, -0.25, 0.1), q)
    msg = roundtrip(build_hil_state_quaternion(MAV, truth))
    assert msg.time_usec == 0  # as PX4 sends it: the time comes from HIL_ACTUATOR_CONTROLS
    sample = to_local(from_hil_state_quaternion(msg, 12.3456), ORIGIN)
    assert sample.t_s == pytest.approx(12.3456, abs=1e-6)
    err = np.abs(np.subtract(sample.position_ned, (1.2345, -0.4321, -2.9876)))
    assert err[0] <= HALF_STEP_N + 1e-6 and err[1] <= HALF_STEP_E + 1e-6 and err[2] <= 0.5e-3
    np.testing.assert_allclose(sample.velocity_ned, (0.5, -0.25, 0.1), atol=0.005)
    np.testing.assert_allclose(sample.q, q, atol=1e-6)
    np.testing.assert_allclose(sample.rates_frd, (0.1, -0.2, 0.3), atol=1e-6)
    assert msg.xacc == round(0.1 / 9.80665 * 1000) and msg.zacc == round(-9.8 / 9.80665 * 1000)


def test_sim_state_position_from_lat_int_or_either_float_encoding() -> None:
    lat, lon, _ = ned_to_geodetic(HOME, (2.0, -3.0, 0.0))
    msg = roundtrip(
        build_sim_state(MAV, world(1.0, (2.0, -3.0, -1.5), (0.0, 0.0, 0.0), (1, 0, 0, 0)))
    )
    # The bundled SITL: degrees in the floats, degE7 (rounded) in lat_int/lon_int, used first.
    assert sim_state_latlon(msg)[2] == "int"
    sample = to_local(from_sim_state(msg, 1.0), ORIGIN)
    assert abs(sample.position_ned[0] - 2.0) <= HALF_STEP_N + 1e-6
    assert abs(sample.position_ned[1] + 3.0) <= HALF_STEP_E + 1e-6
    assert sample.position_ned[2] == pytest.approx(-1.5, abs=1e-4)
    # ArduPilot's SITL: degE7 in the float fields, no lat_int/lon_int (an older dialect).
    ardupilot = SimpleNamespace(lat=lat * 1e7, lon=lon * 1e7)
    got_lat, got_lon, kind = sim_state_latlon(ardupilot)
    assert kind == "float_degE7"
    assert (got_lat, got_lon) == pytest.approx((lat, lon), abs=1e-7)
    # MAVLink's definition: degrees in the floats.
    assert sim_state_latlon(SimpleNamespace(lat=lat, lon=lon, lat_int=0, lon_int=0)) == (
        lat, lon, "float_deg")  # fmt: skip


def sample(t: float, x: float, yaw: float) -> TruthSample:
    return TruthSample(t, (x, 0.0, -3.0), (1.0, 0.0, 0.0), from_euler(0.0, 0.0, yaw), (0, 0, 0))


def test_interpolation_is_linear_in_position_and_slerp_in_attitude() -> None:
    a, b = sample(1.0, 0.0, 3.0), sample(1.1, 0.1, -3.0)  # yaw through +-pi: the short way
    mid = interpolate(a, b, 1.05)
    assert mid.position_ned[0] == pytest.approx(0.05)
    yaw = math.atan2(2 * (mid.q[0] * mid.q[3]), 1 - 2 * mid.q[3] ** 2)
    assert abs(abs(yaw) - math.pi) < 1e-9
    assert slerp(a.q, a.q, 0.3) == pytest.approx(a.q)


def test_pose_at_interpolates_inside_the_history_and_never_across_a_gap() -> None:
    hist = [sample(1.0, 0.0, 0.0), sample(1.04, 0.04, 0.0), sample(1.5, 0.5, 0.0)]
    assert pose_at(hist, 1.02, 0.25).position_ned[0] == pytest.approx(0.02)
    assert pose_at(hist, 1.04, 0.25) is hist[1]
    assert pose_at(hist, 1.2, 0.25) is None  # 0.46 s between the samples around it
    assert pose_at(hist, 1.2, 0.5) is not None
    assert pose_at(hist, 1.6, 0.25) is None  # after the newest: no extrapolation
    assert pose_at(hist, 0.9, 0.25) is None


def heartbeat(system: int, component: int, armed: bool, custom_mode: int) -> object:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
        mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    )
    return roundtrip_from(mav, mav.heartbeat_encode(2, 12, flags, custom_mode, 4))


def roundtrip_from(mav: mavlink.MAVLink, msg: object) -> object:
    return mavlink.MAVLink(None).parse_char(msg.pack(mav))


def test_sim_state_is_stamped_by_the_newest_clock_of_its_own_vehicle() -> None:
    src = TruthSource("sim_state", 50.0, own_system=247)
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    state = build_sim_state(ap, world(0.0, (0, 0, -1), (0, 0, 0), (1, 0, 0, 0)))
    assert src.feed(roundtrip_from(ap, state), 0.0) is None  # no clock yet: dropped
    assert src.unstamped == 1
    src.feed(roundtrip_from(ap, ap.attitude_encode(1234, 0, 0, 0, 0, 0, 0)), 0.0)
    src.feed(roundtrip_from(other, other.attitude_encode(99999, 0, 0, 0, 0, 0, 0)), 0.0)
    src.feed(roundtrip_from(ap, ap.system_time_encode(0, 1200)), 0.0)  # older: not back
    geo = src.feed(roundtrip_from(ap, state), 0.0)
    assert geo is not None and geo.t_s == pytest.approx(1.234)
    other_state = build_sim_state(other, world(0.0, (0, 0, -1), (0, 0, 0), (1, 0, 0, 0)))
    assert src.feed(roundtrip_from(other, other_state), 0.0) is None
    assert src.other_vehicles == 1
    # A clock a second or more back is a restarted autopilot: taken.
    src.feed(roundtrip_from(ap, ap.attitude_encode(20, 0, 0, 0, 0, 0, 0)), 0.0)
    assert src.feed(roundtrip_from(ap, state), 0.0).t_s == pytest.approx(0.02)


def test_requests_repeat_until_every_one_is_answered_and_after_the_truth_stops() -> None:
    src = TruthSource("sim_state", 40.0, own_system=247)
    sink = []
    mav = mavlink.MAVLink(SimpleNamespace(write=sink.append), srcSystem=247, srcComponent=100)
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    assert src.requests(mav, 0.0) and len(sink) == 4
    decoded = [mavlink.MAVLink(None).parse_char(bytes(b)) for b in sink]
    assert [m.param1 for m in decoded[:2]] == [
        mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_SIM_STATE]  # fmt: skip
    assert decoded[1].param2 == pytest.approx(25_000) and decoded[0].target_system == 0
    assert not src.requests(mav, 0.5)  # not before REQUEST_PERIOD_S
    ack = ap.command_ack_encode(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, 0, 247, 100)
    src.feed(roundtrip_from(ap, ap.heartbeat_encode(2, 3, 0, 0, 3)), 0.6)
    for _ in range(3):
        src.feed(roundtrip_from(ap, ack), 0.6)
    assert src.requests(mav, 1.1)  # three answers of four: asked again, now to system 1
    assert mavlink.MAVLink(None).parse_char(bytes(sink[-1])).target_system == 1
    for _ in range(4):
        src.feed(roundtrip_from(ap, ack), 1.2)
    state = build_sim_state(ap, world(0.0, (0, 0, -1), (0, 0, 0), (1, 0, 0, 0)))
    src.feed(roundtrip_from(ap, ap.attitude_encode(1000, 0, 0, 0, 0, 0, 0)), 2.0)
    src.feed(roundtrip_from(ap, state), 2.0)
    assert not src.requests(mav, 2.5)  # answered and flowing
    assert src.requests(mav, 3.2)  # no truth for more than FRESH_S: asked again
    assert TruthSource("px4_sih", 40.0, own_system=247).requests(mav, 0.0) is False


def test_px4s_untimed_truth_is_stamped_by_hil_actuator_controls() -> None:
    # PX4 (v1.14-1.16) sends HIL_STATE_QUATERNION with time_usec 0 on SIH's display link, and
    # HIL_ACTUATOR_CONTROLS (time_usec since boot, ~125 Hz) beside it.
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    src = TruthSource("px4_sih", 25.0, own_system=247)
    truth = world(5.0, (0, 0, -1), (0, 0, 0), (1, 0, 0, 0))
    state = build_hil_state_quaternion(ap, truth)
    assert src.feed(roundtrip_from(ap, state), 0.0) is None and src.unstamped == 1
    clock = ap.hil_actuator_controls_encode(4_996_000, [0.0] * 16, 0, 0)
    src.feed(roundtrip_from(ap, clock), 0.01)
    got = src.feed(roundtrip_from(ap, state), 0.02)
    assert got is not None and got.t_s == pytest.approx(4.996)
    # Unix time in a time_usec is no clock.
    src.feed(
        roundtrip_from(
            ap, ap.hil_actuator_controls_encode(1_766_000_000_000_000, [0.0] * 16, 0, 0)
        ),
        0.03,
    )
    assert src.feed(roundtrip_from(ap, state), 0.04).t_s == pytest.approx(4.996)


def test_status_comes_from_the_autopilots_heartbeat_not_the_cameras() -> None:
    tracker = StatusTracker()
    tracker.feed(heartbeat(1, 1, True, 0x60000))
    cam = mavlink.MAVLink(None, srcSystem=1, srcComponent=100)
    tracker.feed(roundtrip_from(cam, cam.heartbeat_encode(mavlink.MAV_TYPE_CAMERA, 8, 0, 0, 4)))
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    tracker.feed(roundtrip_from(ap, ap.extended_sys_state_encode(0, 2)))
    st = tracker.status(1)
    assert (st.armed, st.custom_mode, st.landed_state) == (1, 0x60000, 2)
    assert tracker.status(2).armed == -1 and tracker.status(None).landed_state == -1


@pytest.mark.parametrize(
    "text", ["tcp://127.0.0.1:5760", "udpin://:19410", "udpin://0.0.0.0:0", "udp:1.2.3.4:5",
             "udpin://0.0.0.0:99999", "udpout://host"],
)  # fmt: skip
def test_link_urls_are_checked(text: str) -> None:
    with pytest.raises(ValueError, match=text.replace(".", r"\.")):
        parse_link_url(text)
    assert parse_link_url("udpout://127.0.0.1:18570").with_port_offset(3).port == 18573


def test_udpout_link_sends_one_datagram_for_a_burst() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind(("127.0.0.1", 0))
        peer.settimeout(2.0)
        url = parse_link_url(f"udpout://127.0.0.1:{peer.getsockname()[1]}")
        link = FollowLink("follow", url, 247, 100)
        try:
            for _ in range(3):
                link.mav.heartbeat_send(6, 8, 0, 0, 4)
            assert link.flush()
            data, addr = peer.recvfrom(65535)
            msgs = mavlink.MAVLink(None).parse_buffer(data)
            assert len(msgs) == 3 and msgs[0].get_srcSystem() == 247
            peer.sendto(data, addr)  # and it reads what comes back, without blocking
            got: list = []
            deadline = time.monotonic() + 2.0
            while not got and time.monotonic() < deadline:
                select.select([link.fileno()], [], [], 0.1)
                got = link.poll()
            assert len(got) == 3 and link.stats.datagrams == 1
        finally:
            link.close()


@pytest.mark.parametrize(
    "args, named",
    [
        (["--follow", "tcp://127.0.0.1:5760", "--source", "px4_sih"], "--follow"),
        (["--follow", "udpin://0.0.0.0:19410", "--source", "gazebo"], "--source"),
        (["--follow", "udpin://0.0.0.0:19410", "--source", "px4_sih", "--target-ned", "1"],
         "--target-ned"),
        (["--follow", "udpin://0.0.0.0:19410", "--source", "px4_sih", "--origin", "47,8"],
         "--origin"),
        (["--follow", "udpin://0.0.0.0:19410", "--source", "px4_sih", "--origin", "95,8,0"],
         "--origin"),
        (["--follow", "udpin://0.0.0.0:19410", "--source", "px4_sih", "--status", "udpin://x"],
         "--status"),
        (["--follow", "udpin://0.0.0.0:65530", "--source", "px4_sih", "--instance", "10"],
         "--follow"),
        (["--follow", "udpin://0.0.0.0:19410", "--source", "sim_state", "--sample-rate", "0"],
         "--sample-rate"),
        (["--follow", "udpin://0.0.0.0:19410", "--source", "px4_sih", "--set", "camera.fps=3"],
         "sitl.camera.fps"),
        (["--source", "px4_sih"], "--follow"),
    ],
)  # fmt: skip
def test_a_bad_option_exits_2_naming_it(args: list[str], named: str, capsys) -> None:
    try:
        code = camera_main(["--profile", str(PROFILE), *args])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    assert named in capsys.readouterr().err


def test_a_port_in_use_exits_1_naming_the_link(capsys) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        code = camera_main(
            ["--profile", str(PROFILE), "--follow", f"udpin://127.0.0.1:{port}",
             "--source", "px4_sih"]
        )  # fmt: skip
    assert code == 1
    err = capsys.readouterr().err
    assert "cannot start" in err and f"follow link udpin://127.0.0.1:{port}" in err
