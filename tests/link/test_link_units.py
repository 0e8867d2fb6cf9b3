"""The link's pure parts: URLs, profile section, setpoint encodings, modes, clock, telemetry
decoding, GCS helpers, signing keys and the tlog format."""

from __future__ import annotations

import hashlib
import math
import random
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import PROFILE

from companion.link import (
    AttitudeSetpoint,
    FlightMode,
    LinkConfig,
    LinkConfigError,
    Px4Modes,
    VelocitySetpoint,
    hold_attitude,
    hold_like,
    hold_velocity,
    load_link_config,
    with_instance,
)
from companion.link.clock import AutopilotClock
from companion.link.gcs import named_value_float_message, statustext_messages
from companion.link.modes import ArduCopterModes, px4_custom_mode
from companion.link.setpoints import encode_setpoint, quat_from_euler
from companion.link.signing import read_signing_key
from companion.link.state import TelemetryDecoder, VehicleState
from companion.link.tlog import TlogWriter
from companion.link.url import SerialUrl, UdpUrl, parse_url
from companion.schema import ProfileError, build
from companion.vision.attitude import AttitudeHistory


def roundtrip(msg, mav):
    """Pack ``msg`` and parse it back with a fresh parser, as the autopilot would."""
    return mavlink.MAVLink(None).parse_buffer(msg.pack(mav))[0]


# ------------------------------------------------------------------------------ URLs, config
@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("udpin://0.0.0.0:14540", UdpUrl(True, "0.0.0.0", 14540)),
        ("udpout://127.0.0.1:14580", UdpUrl(False, "127.0.0.1", 14580)),
        ("serial:///dev/ttyAMA0:921600", SerialUrl("/dev/ttyAMA0", 921600)),
        ("/dev/ttyAMA0:921600", SerialUrl("/dev/ttyAMA0", 921600)),
        ("/dev/ttyUSB0", SerialUrl("/dev/ttyUSB0", 57600)),
    ],
)
def test_urls_parse(text, expected):
    assert parse_url(text) == expected


@pytest.mark.parametrize(
    "text", ["udp://0.0.0.0:14540", "udpin://:14540", "udpin://host:99999", "tty0", "/dev/x:fast"]
)
def test_bad_urls_are_refused_with_the_url_named(text):
    with pytest.raises(LinkConfigError, match="link url"):
        parse_url(text)


def test_profile_link_section_and_instance_offset():
    cfg = load_link_config(PROFILE)
    assert cfg.url == "udpin://0.0.0.0:14540" and cfg.own_component == 191
    assert cfg.setpoint_rate_hz >= 20 and "ATTITUDE_QUATERNION" in cfg.stream_rates_hz
    moved = with_instance(cfg, 7)
    assert moved.url == "udpin://0.0.0.0:14547"
    assert (moved.target_system, moved.source_system) == (8, 8)
    assert cfg.url == "udpin://0.0.0.0:14540"  # a copy: the original is untouched
    serial = with_instance(LinkConfig(url="/dev/ttyAMA0:921600", own_system=10), 2)
    assert serial.url == "/dev/ttyAMA0:921600" and serial.own_system == 12


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ({"url": "http://x:1"}, "link.url"),
        ({"setpoint_rate_hz": 10}, "link.setpoint_rate_hz"),
        ({"target_system": 0}, "link.target_system"),
        ({"stream_rates_hz": {"NOT_A_MESSAGE": 5}}, "link.stream_rates_hz"),
        ({"autopilot": "inav"}, "link.autopilot"),
        ({"rate": 20}, "link.rate"),
    ],
)
def test_profile_errors_name_the_dotted_key(section, key):
    with pytest.raises(ProfileError) as info:
        build(LinkConfig, section, "link")
    assert info.value.key == key


# ------------------------------------------------------------------------------ setpoints
def test_velocity_setpoint_encodings():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    plain = roundtrip(encode_setpoint(mav, VelocitySetpoint((1.0, -2.0, 0.5)), 1234, 3, 1), mav)
    assert plain.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert plain.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
    assert plain.type_mask == 1479  # velocity + yaw rate, as MAVSDK/PX4 examples use
    assert (plain.vx, plain.vy, plain.vz) == (1.0, -2.0, 0.5)
    assert (plain.time_boot_ms, plain.target_system, plain.target_component) == (1234, 3, 1)
    ff = roundtrip(
        encode_setpoint(mav, VelocitySetpoint((0.1, 0, 0), (0.5, -0.25, 1.0), 0.2), 0, 1, 1), mav
    )
    assert ff.type_mask == 1031  # velocity + acceleration + yaw rate
    assert (ff.afx, ff.afy, ff.afz) == (0.5, -0.25, 1.0)
    assert ff.yaw_rate == pytest.approx(0.2)
    assert ff.type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    assert not ff.type_mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def test_attitude_setpoint_encoding_and_checks():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    q = quat_from_euler(0.1, -0.2, 0.3)
    msg = roundtrip(encode_setpoint(mav, AttitudeSetpoint(q, 0.25, 0.6), 99, 1, 1), mav)
    assert msg.get_type() == "SET_ATTITUDE_TARGET" and msg.type_mask == 3
    assert list(msg.q) == pytest.approx(list(q), abs=1e-6)
    assert (msg.body_yaw_rate, msg.thrust) == pytest.approx((0.25, 0.6))
    with pytest.raises(ValueError, match="unit quaternion"):
        AttitudeSetpoint((1.0, 0.1, 0.0, 0.0))
    with pytest.raises(ValueError, match="thrust"):
        AttitudeSetpoint((1.0, 0.0, 0.0, 0.0), 0.0, 1.2)
    with pytest.raises(ValueError, match="finite"):
        VelocitySetpoint((math.nan, 0.0, 0.0))


@given(st.floats(-1.4, 1.4), st.floats(-1.4, 1.4), st.floats(-math.pi + 1e-3, math.pi - 1e-3))
def test_quat_from_euler_is_zyx(roll, pitch, yaw):
    w, x, y, z = quat_from_euler(roll, pitch, yaw)
    # Back to ZYX Euler with the standard formulas.
    assert math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)) == pytest.approx(roll, abs=1e-9)
    assert math.asin(2 * (w * y - z * x)) == pytest.approx(pitch, abs=1e-9)
    assert math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(yaw, abs=1e-9)


def test_hold_helpers():
    assert hold_velocity() == VelocitySetpoint((0.0, 0.0, 0.0), None, 0.0)
    assert hold_velocity((0.1, -0.2, 0.05)) == VelocitySetpoint((0.1, -0.2, 0.05), None, 0.0)
    level = hold_attitude(0.5, 0.45)
    assert level.thrust == 0.45 and level.yaw_rate == 0.0
    assert level.q == pytest.approx((math.cos(0.25), 0.0, 0.0, math.sin(0.25)))
    tilted = AttitudeSetpoint(quat_from_euler(0.2, 0.0, 0.5), 0.1, 0.7)
    assert hold_like(tilted, 0.5, 0.45) == level
    assert hold_like(VelocitySetpoint((1.0, 0, 0)), 0.5, 0.45) == hold_velocity()


# ------------------------------------------------------------------------------ modes
def test_px4_modes_match_the_measured_custom_modes():
    px4 = Px4Modes()
    measured = {  # real PX4 v1.16 HEARTBEATs, as recorded
        FlightMode.OFFBOARD: 393216,
        FlightMode.POSITION: 196608,
        FlightMode.HOLD: 50593792,
        FlightMode.LAND: 100925440,
        FlightMode.TAKEOFF: 33816576,
    }
    for mode, custom in measured.items():
        assert px4.custom_mode(mode) == custom
        assert px4.decode(custom) is mode
    assert px4.label(50593792) == "AUTO.LOITER" and px4.label(393216) == "OFFBOARD"
    assert px4.decode(px4_custom_mode(4, 4)) is FlightMode.OTHER  # AUTO.MISSION
    assert px4.decode(px4_custom_mode(3, 1)) is FlightMode.POSITION  # POSCTL.ORBIT
    assert px4.set_mode_params(FlightMode.OFFBOARD) == (1.0, 6.0, 0.0)
    assert px4.set_mode_params(FlightMode.HOLD) == (1.0, 4.0, 3.0)


def test_arducopter_modes():
    ardu = ArduCopterModes()
    assert ardu.decode(4) is FlightMode.OFFBOARD and ardu.decode(20) is FlightMode.OFFBOARD
    assert ardu.decode(9) is FlightMode.LAND and ardu.label(4) == "GUIDED"
    assert ardu.set_mode_params(FlightMode.OFFBOARD) == (1.0, 4.0, 0.0)
    with pytest.raises(KeyError):
        ardu.set_mode_params(FlightMode.TAKEOFF)


# ------------------------------------------------------------------------------ clock
@pytest.mark.parametrize("rate", [1.0, 5.0, 10.0])
def test_clock_recovers_rate_and_offset_from_delayed_stamps(rate):
    rng = random.Random(3)
    clock = AutopilotClock()
    boot_local = 1000.0  # the autopilot booted at local 1000 s
    for k in range(2000):  # 2 s of messages at 1 kHz local, each delayed 0.1..3 ms (+ spikes)
        t_send = 1005.0 + k * 1e-3
        delay = rng.uniform(1e-4, 3e-3) + (0.05 if rng.random() < 0.02 else 0.0)
        stamp_us = (t_send - boot_local) * rate * 1e6
        clock.add_stamp(t_send + delay, int(stamp_us // 1000) * 1000)  # time_boot_ms resolution
    assert clock.rate == pytest.approx(rate, rel=2e-3)
    now = 1007.5
    truth = (now - boot_local) * rate * 1e6
    # Within the smallest delay plus the 1 ms stamp resolution, in autopilot time.
    assert abs(clock.estimate(now) - truth) < (1e-4 * rate * 1e6 + 1000) * 2
    assert clock.local_delay(1.0) == pytest.approx(1.0 / rate, rel=2e-3)


def test_clock_defaults_timesync_bounds_and_reboot():
    clock = AutopilotClock()
    assert clock.estimate(5.0) is None and clock.rate == 1.0
    assert not clock.rate_known and clock.local_delay(1.0) == pytest.approx(0.1)  # pace early
    clock.add_stamp(10.0, 2_000_000)
    assert clock.estimate(10.5) == 2_500_000  # one sample: real time assumed
    assert clock.estimate(9.0) == 1_000_000
    # A TIMESYNC round trip bounds the clock from both sides.
    ts = AutopilotClock()
    for k in range(50):
        sent = 100.0 + 0.02 * k
        received = sent + 0.004
        ts.add_timesync(sent, received, (sent + 0.001 - 90.0) * 1e6)  # stamped 1 ms after sending
    # The reply says: at most 1 ms ahead of the truth when sent, at least 3 ms behind when
    # received; the estimate stays inside that band.
    truth = (101.0 - 90.0) * 1e6
    assert truth - 3_000 - 1 <= ts.estimate(101.0) <= truth + 1_000 + 1
    # The autopilot restarted: its stamps jump back, the clock starts over.
    clock.add_stamp(11.0, 3_000_000)
    clock.add_stamp(12.0, 5_000)
    assert clock.resets == 1 and len(clock) == 1
    assert clock.estimate(12.0) == 5_000


def test_clock_refits_as_stamps_arrive_not_when_read():
    clock = AutopilotClock(refit_s=0.05)
    for k in range(100):  # 1 s at 100 Hz, real time
        clock.add_stamp(10.0 + k * 0.01, 1e6 + k * 10_000)
    fit = clock._fit
    assert fit is not None and fit[0] == pytest.approx(1.0)
    for _ in range(3):  # reads, however many and however late, never refit (the tick's path)
        clock.estimate(12.0)
    assert clock._fit is fit
    # The autopilot's clock now runs twice as fast: once the 3 s window holds only the new
    # stamps, the fit made as they arrived has that rate.
    for k in range(1, 400):
        clock.add_stamp(10.99 + k * 0.01, 1.99e6 + k * 20_000)
    assert clock._fit is not fit and clock.rate == pytest.approx(2.0, rel=1e-3)


def test_clock_never_estimates_below_a_stamp_already_received():
    clock = AutopilotClock(refit_s=10.0)  # a stale fit
    for k in range(20):
        clock.add_stamp(k * 0.01, k * 10_000)
    clock.add_stamp(0.30, 900_000)  # the autopilot jumped ahead (a SITL catching up)
    assert clock.estimate(0.30) >= 900_000


# ------------------------------------------------------------------------------ telemetry
class Autopilot:
    """Encodes what a PX4 autopilot (system 1, component 1) would send."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def __call__(self, msg):
        return roundtrip(msg, self.mav)


def test_decoder_fills_state_history_and_mode_changes():
    ap = Autopilot()
    state, clock = VehicleState(), AutopilotClock()
    history = AttitudeHistory()
    changes = []
    dec = TelemetryDecoder(state, clock, Px4Modes(), [history], changes.append)
    armed_hold = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    dec.handle(ap(ap.mav.heartbeat_encode(2, 12, armed_hold, 50593792, 4)), 1.0)
    assert state.armed and state.mode is FlightMode.HOLD and state.autopilot_type == 12
    q = quat_from_euler(0.0, 0.0, -0.174)
    for k in range(10):
        dec.handle(
            ap(ap.mav.attitude_quaternion_encode(1000 + 20 * k, *q, 0, 0, 0)), 1.0 + k * 4e-3
        )
    # ATTITUDE of an instant already seen is not pushed twice.
    dec.handle(ap(ap.mav.attitude_encode(1180, 0.0, 0.0, -0.174, 0, 0, 0)), 1.05)
    assert len(history) == 10 and history.span_us == (1_000_000, 1_180_000)
    assert history.at(1_090_000) == pytest.approx(q, abs=1e-6)
    dec.handle(ap(ap.mav.attitude_encode(1200, 0.1, 0.0, -0.174, 0, 0, 0)), 1.06)
    assert state.attitude.q == pytest.approx(quat_from_euler(0.1, 0.0, -0.174), abs=1e-6)
    dec.handle(ap(ap.mav.local_position_ned_encode(1210, 1, 2, -3, 0.5, -0.25, 0.1)), 1.07)
    assert state.velocity_ned == pytest.approx((0.5, -0.25, 0.1))
    assert state.velocity_time_us == 1_210_000 and state.position_ned == pytest.approx((1, 2, -3))
    dec.handle(ap(ap.mav.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR)), 1.08)
    assert state.in_air
    assert state.healthy(1.2, 0.5) and not state.healthy(1.7, 0.5)
    dec.handle(ap(ap.mav.heartbeat_encode(2, 12, armed_hold, 393216, 4)), 1.1)
    assert [c.label for c in changes] == ["AUTO.LOITER", "OFFBOARD"]
    assert state.mode_changes[-1].mode is FlightMode.OFFBOARD
    assert clock.estimate(1.08) >= 1_210_000  # the stamps drive the clock


def test_statustext_chunks_are_reassembled():
    ap = Autopilot()
    state = VehicleState()
    dec = TelemetryDecoder(state, AutopilotClock(), Px4Modes())
    long_text = "Failsafe activated: offboard signal lost, switching to Hold mode now " * 2
    for msg in statustext_messages(ap.mav, mavlink.MAV_SEVERITY_WARNING, long_text):
        dec.handle(ap(msg), 1.0)
    dec.handle(ap(ap.mav.statustext_encode(6, b"Armed by external command")), 1.1)
    assert [t.text for t in state.statustexts] == [long_text, "Armed by external command"]
    assert state.statustexts[0].severity == mavlink.MAV_SEVERITY_WARNING


def test_statustext_and_named_value_float_helpers():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    (short,) = statustext_messages(mav, 6, "servo started")
    assert (short.id, short.chunk_seq) == (0, 0)
    exact = statustext_messages(mav, 6, "x" * 100)
    assert len(exact) == 3 and not exact[-1].text  # an empty chunk ends the text
    assert len({m.id for m in exact}) == 1 and exact[0].id != 0
    with pytest.raises(ValueError, match="severity"):
        statustext_messages(mav, 9, "x")
    nvf = roundtrip(named_value_float_message(mav, 4321, "solve_ms", 1.25), mav)
    assert (nvf.name, nvf.value, nvf.time_boot_ms) == ("solve_ms", 1.25, 4321)
    with pytest.raises(ValueError, match="10 ASCII"):
        named_value_float_message(mav, 0, "much_too_long", 0.0)


# ------------------------------------------------------------------------------ signing, tlog
def test_signing_keys(tmp_path):
    hex_file = tmp_path / "hex"
    key = bytes(range(32))
    hex_file.write_text(key.hex() + "\n")
    assert read_signing_key(hex_file) == key
    raw = tmp_path / "raw"
    raw.write_bytes(key)
    assert read_signing_key(raw) == key
    phrase = tmp_path / "phrase"
    phrase.write_text("ibvs test passphrase\n")
    assert read_signing_key(phrase) == hashlib.sha256(b"ibvs test passphrase").digest()
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(LinkConfigError, match="empty"):
        read_signing_key(tmp_path / "empty")
    with pytest.raises(LinkConfigError, match="missing"):
        read_signing_key(tmp_path / "missing")


def test_tlog_format_reads_back_with_mavutil(tmp_path):
    path = tmp_path / "sub" / "x.tlog"
    log = TlogWriter(path)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    t0 = 1_765_000_000.0
    for k in range(5):
        log.write(mav.attitude_encode(k * 20, 0.1 * k, 0, 0, 0, 0, 0).pack(mav), t0 + k * 0.02)
    log.close()
    data = path.read_bytes()
    assert struct.unpack(">Q", data[:8])[0] == int(t0 * 1e6)
    mlog = mavutil.mavlink_connection(str(path))
    got = []
    while (msg := mlog.recv_match(type="ATTITUDE")) is not None:
        got.append((msg.time_boot_ms, round(msg._timestamp - t0, 3)))
    assert got == [(k * 20, round(k * 0.02, 3)) for k in range(5)]
