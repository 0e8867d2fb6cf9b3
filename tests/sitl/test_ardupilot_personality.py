"""The SITL's ``--autopilot ardupilot`` personality over real UDP with plain pymavlink.

ArduCopter's behaviour as measured on ArduCopter SITL and as its source reads: mode numbers in
custom_mode, takeoff only in GUIDED with param7 above home, GUIDED stopping (holding) after
GUID_TIMEOUT without setpoints and staying GUIDED, velocity targets with an acceleration
feed-forward flown as ArduCopter shapes them (the feed-forward integrated), GUIDED_NOGPS
dropping SET_ATTITUDE_TARGET type_mask 3 and flying 7, thrust as a climb rate unless
GUID_OPTIONS bit 3 is set, angle boost, LOITER under the RC throttle stick, BRAKE holding.
The tests run in file order on one vehicle (a flight).
"""

from __future__ import annotations

import math
import time

import pytest
from mavclient import MavClient
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import running_sitl

from sitl.autopilot.ardupilot import (
    ClimbRateHold,
    angle_boosted,
    climb_rate_of_thrust,
    integrate_body_rates,
)
from sitl.autopilot.ardupilot_inputs import (
    RcThrottle,
    attitude_target_dropped,
    pilot_climb_rate,
)
from sitl.autopilot.quat import from_euler, yaw_of
from sitl.autopilot.shaping import ShapingLimits, VelAccelShaper, sqrt_controller

pytestmark = pytest.mark.integration

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
STABILIZE, GUIDED, LOITER, LAND, BRAKE, GUIDED_NOGPS = 0, 4, 5, 9, 17, 20
ALL_RATES_IGNORED = 7  # SET_ATTITUDE_TARGET: attitude + thrust, every body rate ignored
SPEED = 5.0  # sim seconds per wall second


@pytest.fixture(scope="module")
def copter():
    with running_sitl("--no-camera", "--autopilot", "ardupilot", speed=SPEED) as sitl:
        client = MavClient(sitl.api_port, sitl.system_id)
        client.wait_heartbeat()
        yield client
        client.close()


def _mode(client: MavClient, number: int, timeout: float = 5.0):
    return client.recv(
        "HEARTBEAT",
        timeout,
        cond=lambda m: m.get_srcComponent() == 1 and m.custom_mode == number,
    )


def _set_mode(client: MavClient, number: int) -> int:
    return client.command(mavlink.MAV_CMD_DO_SET_MODE, 1.0, float(number), 0.0)


def _newest(client: MavClient, kind: str):
    """The newest ``kind`` message (older ones still queued in the socket are skipped)."""
    msg = client.recv(kind)
    while (nxt := client.conn.recv_match(type=kind, blocking=False)) is not None:
        if nxt.get_srcSystem() == client.target_system:
            msg = nxt
    return msg


def _pos(client: MavClient):
    return _newest(client, "LOCAL_POSITION_NED")


def _stream(client: MavClient, sim_s: float, send) -> None:
    """Call ``send()`` at 20 Hz of sim time for ``sim_s`` sim seconds."""
    end = time.monotonic() + sim_s / SPEED
    while time.monotonic() < end:
        send()
        _pos(client)  # keep the socket drained
        time.sleep(0.05 / SPEED)


def _param_set(client: MavClient, name: str, value: float):
    client.conn.mav.param_set_send(
        client.target_system, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32
    )
    return client.recv("PARAM_VALUE", 3.0, cond=lambda m: m.param_id == name)


LEVEL = (1.0, 0.0, 0.0, 0.0)
ARDU_LIMITS = ShapingLimits(accel_xy=2.5, accel_z=1.0, jerk_xy=5.0, jerk_z=5.0)  # defaults


def _attitude(client: MavClient, q, thrust: float):
    """What ArduCopter flies: SET_ATTITUDE_TARGET with every body rate ignored (mask 7)."""
    return lambda: client.send_attitude(q, thrust, type_mask=ALL_RATES_IGNORED)


def test_attitude_masks_are_read_as_arducopter_reads_them():
    assert attitude_target_dropped(3, LEVEL) == "body rates neither all ignored nor all given"
    assert attitude_target_dropped(1, LEVEL) is not None
    assert attitude_target_dropped(7, LEVEL) is None
    assert attitude_target_dropped(0, LEVEL) is None
    assert attitude_target_dropped(7 | 64, LEVEL) == "thrust ignored"
    assert attitude_target_dropped(7, (0.9, 0.0, 0.0, 0.0)) == "quaternion not of unit length"
    assert attitude_target_dropped(128 | 7, (0.0, 0.0, 0.0, 0.0)) is None  # zero rates


def test_shaper_integrates_the_feed_forward_into_the_velocity():
    """A constant (v, a) re-sent at 20 Hz is flown a / (jerk / accel) = a / 2 s ahead of v."""
    s = VelAccelShaper(ARDU_LIMITS)
    s.reset((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for k in range(400):
        if k % 5 == 0:  # 0.01 s steps, a message every 0.05 s
            s.set_target((0.3, 0.0, 0.0), (1.0, 0.0, 0.0))
        _, v, _ = s.step(0.01)
    assert v[0] == pytest.approx(0.3 + 1.0 / 2.0 + 0.025, abs=0.03)
    # Without the feed-forward the same velocity is reached, never passed.
    s.reset((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    peak = 0.0
    for _ in range(400):
        s.set_target((0.3, 0.0, 0.0), (0.0, 0.0, 0.0))
        peak = max(peak, s.step(0.01)[1][0])
    assert peak == pytest.approx(0.3, abs=0.005)
    # Velocity at the message's time and the acceleration that follows it: flown as sent.
    s.reset((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    for k in range(100):
        t = k * 0.01
        if k % 5 == 0:
            s.set_target((0.5 * t, 0.0, 0.0), (0.5, 0.0, 0.0))
        _, v, _ = s.step(0.01)
    assert v[0] == pytest.approx(0.5, abs=0.06)


def test_sqrt_controller_is_linear_then_square_root():
    assert sqrt_controller(0.1, 2.0, 5.0, 0.0) == pytest.approx(0.2)
    big = sqrt_controller(10.0, 2.0, 5.0, 0.0)
    assert big == pytest.approx(math.sqrt(2 * 5.0 * (10.0 - 0.5 * 5.0 / 4.0)))
    assert sqrt_controller(0.01, 2.0, 5.0, 0.1) == pytest.approx(0.01 * 2.0)
    assert sqrt_controller(-0.01, 200.0, 5.0, 0.1) == pytest.approx(-0.1)  # closes in dt


def test_throttle_stick_climb_rate_and_override():
    assert pilot_climb_rate(1000, 250, 0, 100) == pytest.approx(-2.5)  # DN 0: PILOT_SPEED_UP
    assert pilot_climb_rate(1000, 250, 150, 100) == pytest.approx(-1.5)
    assert pilot_climb_rate(1500, 250, 0, 100) == 0.0
    assert pilot_climb_rate(2000, 250, 0, 100) == pytest.approx(2.5)
    rc = RcThrottle()
    assert rc.pwm(0.0, 3.0) == 1000  # no stick input: throttle low
    rc.override(1.0, 1500)
    assert rc.pwm(3.9, 3.0) == 1500
    rc.override(2.0, 65535)  # "leave as is"
    assert rc.pwm(3.9, 3.0) == 1500
    assert rc.pwm(4.1, 3.0) == 1000  # lapsed after RC_OVERRIDE_TIME
    assert rc.pwm(99.0, -1.0) == 1500  # never lapses
    assert rc.pwm(1.5, 0.0) == 1000  # overrides off
    rc.override(5.0, 0)
    assert rc.pwm(5.1, -1.0) == 1000  # released


def test_angle_boost_and_body_rate_integration():
    tilted = from_euler(0.0, math.radians(20.0), 0.0)
    assert angle_boosted(0.4, tilted) == pytest.approx(0.4 / math.cos(math.radians(20.0)))
    assert angle_boosted(0.4, LEVEL) == pytest.approx(0.4)
    q = LEVEL
    for _ in range(100):
        q = integrate_body_rates(q, (0.0, 0.0, 0.5), 0.01)
    assert yaw_of(q) == pytest.approx(0.5, abs=1e-6)


def test_climb_rate_mapping_is_arducopters():
    assert climb_rate_of_thrust(0.5, 2.5, 1.5) == 0.0
    assert climb_rate_of_thrust(1.0, 2.5, 1.5) == pytest.approx(2.5)
    assert climb_rate_of_thrust(0.0, 2.5, 1.5) == pytest.approx(-1.5)
    assert climb_rate_of_thrust(0.75, 2.5, 1.5) == pytest.approx(1.25)
    assert climb_rate_of_thrust(7.0, 2.5, 1.5) == pytest.approx(2.5)  # clamped


def test_climb_hold_pushes_against_a_sink_and_tilt():
    hold = ClimbRateHold(0.5, (0.05, 1.0))
    hold.thrust(0.0, 0.0, 10.0, 0.0, LEVEL)
    sinking = hold.thrust(0.1, 0.0, 10.0, -1.0, LEVEL)
    assert sinking > 0.5
    tilted = (math.cos(0.25), math.sin(0.25), 0.0, 0.0)  # 30 deg roll
    hold.reset()
    assert hold.thrust(0.0, 0.0, 10.0, 0.0, tilted) == pytest.approx(0.5 / math.cos(0.5))


def test_heartbeat_is_arducopter_in_stabilize(copter):
    hb = copter.wait_heartbeat()
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == STABILIZE
    value = _param_set(copter, "GUID_OPTIONS", 0)
    assert value.param_type == mavlink.MAV_PARAM_TYPE_INT32


def test_heartbeat_interval_is_accepted_unlike_px4(copter):
    hb = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    assert copter.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, hb, 1e6 / 5) == ACCEPTED
    try:
        t0 = copter.recv("ATTITUDE").time_boot_ms
        beats, t = 0, t0
        while t - t0 < 2000:
            msg = copter.recv(["ATTITUDE", "HEARTBEAT"])
            if msg.get_type() == "ATTITUDE":
                t = msg.time_boot_ms
            elif msg.get_srcComponent() == 1:
                beats += 1
        assert beats >= 8  # 5 Hz of sim time for 2 s (1 Hz: 2)
    finally:
        copter.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, hb, 0)


def test_takeoff_needs_guided_then_climbs_above_home_and_stays_guided(copter):
    assert copter.arm() == ACCEPTED
    assert copter.takeoff(3.0) == mavlink.MAV_RESULT_FAILED  # STABILIZE
    assert _set_mode(copter, GUIDED) == ACCEPTED
    hb = _mode(copter, GUIDED)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert copter.takeoff(3.0) == ACCEPTED  # param7: 3 m above home, not AMSL
    deadline = time.monotonic() + 12.0 / SPEED + 3.0
    while _pos(copter).z > -2.85:
        assert time.monotonic() < deadline, "takeoff did not reach 3 m"
    assert _mode(copter, GUIDED).custom_mode == GUIDED


def test_guided_follows_velocity_and_ignores_attitude(copter):
    start = _pos(copter)
    _stream(copter, 0.5, lambda: copter.send_attitude((0.966, 0.0, -0.259, 0.0), 0.5))
    assert abs(_pos(copter).x - start.x) < 0.2  # attitude refused in GUIDED
    _stream(copter, 3.0, lambda: copter.send_velocity(1.0, 0.0, 0.0))
    p = _pos(copter)
    assert p.vx > 0.7
    assert p.x - start.x > 1.5
    assert abs(p.z - start.z) < 0.3


def test_guided_timeout_holds_position_and_stays_guided(copter):
    t0 = time.monotonic()
    moving = _pos(copter)
    assert moving.vx > 0.7
    # Within GUID_TIMEOUT (3 s) the last velocity is still flown.
    time.sleep(2.0 / SPEED)
    assert _pos(copter).vx > 0.7
    time.sleep(max(0.0, t0 + 5.0 / SPEED - time.monotonic()))
    first = _pos(copter)
    time.sleep(2.0 / SPEED)
    later = _pos(copter)
    assert math.hypot(later.vx, later.vy) < 0.2
    assert math.hypot(later.x - first.x, later.y - first.y) < 0.3
    assert _mode(copter, GUIDED).custom_mode == GUIDED  # no failsafe mode change


def test_guided_flies_the_acceleration_feed_forward_integrated(copter):
    """0.3 m/s with 1 m/s^2 of feed-forward re-sent at 20 Hz: ArduCopter's shaping flies
    about 0.3 + 1 / (PSC_JERK_XY / WPNAV_ACCEL) = 0.8 m/s, as the real one flew twice the
    velocity; the same velocity without the feed-forward is flown as sent."""
    _stream(copter, 4.0, lambda: copter.send_velocity_accel((0.3, 0.0, 0.0), (1.0, 0.0, 0.0)))
    assert _pos(copter).vx == pytest.approx(0.82, abs=0.12)
    _stream(copter, 4.0, lambda: copter.send_velocity(0.3, 0.0, 0.0))
    assert _pos(copter).vx == pytest.approx(0.3, abs=0.06)
    # The lead is the shaping's, 1 / (jerk / accel) s of feed-forward: WPNAV_ACCEL doubled
    # (taken when GUIDED starts its velocity control) doubles it.
    _stream(copter, 3.0, lambda: copter.send_velocity(0.0, 0.0, 0.0))
    assert _param_set(copter, "WPNAV_ACCEL", 500.0).param_value == 500.0
    assert _set_mode(copter, BRAKE) == ACCEPTED
    assert _set_mode(copter, GUIDED) == ACCEPTED
    _stream(copter, 4.0, lambda: copter.send_velocity_accel((0.3, 0.0, 0.0), (1.0, 0.0, 0.0)))
    assert _pos(copter).vx == pytest.approx(1.32, abs=0.15)
    assert _param_set(copter, "WPNAV_ACCEL", 250.0).param_value == 250.0
    _stream(copter, 3.0, lambda: copter.send_velocity(0.0, 0.0, 0.0))
    assert abs(_pos(copter).vx) < 0.1


def test_a_hovering_start_holds_its_height_in_loiter_with_no_stick_input():
    """A scenario that starts in the air is a pilot's hover: LOITER keeps the height with no
    RC override (the default RC's low stick landed the paper scenario in 3.5 s whenever the
    companion took more than a second to connect)."""
    with running_sitl(
        "--no-camera", "--autopilot", "ardupilot", "--scenario", "paper", speed=SPEED
    ) as sitl:
        client = MavClient(sitl.api_port, sitl.system_id)
        try:
            client.wait_heartbeat()
            _mode(client, LOITER)
            z0 = _pos(client).z
            _stream(client, 4.0, lambda: None)
            last = _pos(client)
            assert z0 < -1.0  # flying
            assert abs(last.z - z0) < 0.1 and abs(last.vz) < 0.1
        finally:
            client.close()


def test_loiter_follows_the_throttle_stick_and_brake_ignores_it(copter):
    """With no pilot input the SITL's RC holds the throttle low, as ArduPilot SITL's: LOITER
    descends; mid stick (an RC override) holds; BRAKE holds whatever the stick says."""
    copter.rc_throttle(1500)
    assert _set_mode(copter, LOITER) == ACCEPTED
    _mode(copter, LOITER)
    z0 = _pos(copter).z
    _stream(copter, 1.0, lambda: copter.rc_throttle(1500))
    assert abs(_pos(copter).z - z0) < 0.1
    copter.rc_throttle(0)  # released: the default RC, throttle low
    _stream(copter, 0.8, lambda: None)
    assert _pos(copter).vz > 0.8  # sinking (NED z down)
    assert _set_mode(copter, BRAKE) == ACCEPTED
    _mode(copter, BRAKE)
    _stream(copter, 1.5, lambda: None)
    first = _pos(copter)
    _stream(copter, 1.5, lambda: None)
    later = _pos(copter)
    assert abs(later.vz) < 0.1
    assert abs(later.z - first.z) < 0.1
    assert later.z < -1.0  # still in the air


def test_guided_nogps_thrust_is_a_climb_rate_by_default(copter):
    copter.conn.mav.set_mode_send(
        copter.target_system, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED_NOGPS
    )
    _mode(copter, GUIDED_NOGPS)
    _stream(copter, 0.5, lambda: copter.send_velocity(0.0, 0.0, -2.0))  # refused in NOGPS
    z0 = _pos(copter).z
    _stream(copter, 2.0, _attitude(copter, LEVEL, 0.5))
    assert abs(_pos(copter).z - z0) < 0.15  # 0.5 holds altitude
    _stream(copter, 3.0, _attitude(copter, LEVEL, 0.6))
    climb = -_pos(copter).vz
    assert climb == pytest.approx(0.2 * 2.5, abs=0.15)  # (0.6 - 0.5) * 2 * WPNAV_SPEED_UP
    _stream(copter, 2.0, _attitude(copter, LEVEL, 0.5))
    assert abs(_pos(copter).vz) < 0.15


def _climb_over_roll_doublet(copter: MavClient, thrust: float) -> float:
    """Roll +20, -20, +20 deg (0.5, 1, 0.5 s: no drift left) at ``thrust``; the climb (m/s)
    gained, measured after a level second at the hover thrust would not show it."""
    roll = math.radians(20.0)
    vz0 = _pos(copter).vz
    for sign, sim_s in ((1, 0.5), (-1, 1.0), (1, 0.5)):
        _stream(copter, sim_s, _attitude(copter, from_euler(sign * roll, 0.0, 0.0), thrust))
    climb = -(_pos(copter).vz - vz0)
    _stream(copter, 3.0, _attitude(copter, LEVEL, 0.5))
    return climb


def test_guided_nogps_drops_mask_3_and_flies_mask_7(copter):
    """Mask 3 (roll and pitch rate ignored, yaw rate given): ill-defined body rates since
    ArduCopter's 2024 change, so the level hold goes on; mask 7 flies the same attitude."""
    pitch = math.radians(-5.0)
    nose_down = from_euler(0.0, pitch, 0.0)
    x0 = _pos(copter).x
    _stream(copter, 1.5, lambda: copter.send_attitude(nose_down, 0.5, type_mask=3))
    assert abs(_newest(copter, "ATTITUDE").pitch) < math.radians(1.0)
    assert abs(_pos(copter).x - x0) < 0.3
    _stream(copter, 1.0, _attitude(copter, nose_down, 0.5))
    assert _newest(copter, "ATTITUDE").pitch == pytest.approx(pitch, abs=math.radians(0.5))
    assert _pos(copter).vx > 0.2  # nose down: moving north
    _stream(copter, 1.0, _attitude(copter, from_euler(0.0, -pitch, 0.0), 0.5))  # brake
    _stream(copter, 2.0, _attitude(copter, LEVEL, 0.5))


def test_guid_options_8_makes_thrust_real_thrust(copter):
    assert _param_set(copter, "GUID_OPTIONS", 8).param_value == 8.0  # a float, as ArduPilot
    _stream(copter, 1.0, _attitude(copter, LEVEL, 0.6))
    climb = -_pos(copter).vz
    assert climb > 1.2  # 0.6 against a 0.5 hover thrust: about 2 m/s^2 up, unbounded
    _stream(copter, 1.0, _attitude(copter, LEVEL, 0.4))  # about as much down: back near 0
    _stream(copter, 1.0, _attitude(copter, LEVEL, 0.5))
    # Angle boost: ArduCopter divides the thrust by cos(tilt) itself, so the thrust that holds
    # altitude at 20 deg of roll is the level hover thrust; sending 0.5 / cos(20 deg) climbs.
    assert _climb_over_roll_doublet(copter, 0.5 / math.cos(math.radians(20.0))) > 0.6
    assert abs(_climb_over_roll_doublet(copter, 0.5)) < 0.25
    assert _param_set(copter, "GUID_OPTIONS", 0).param_value == 0.0
    _stream(copter, 3.0, _attitude(copter, LEVEL, 0.5))
    assert abs(_pos(copter).vz) < 0.2


def test_land_descends_and_disarms_in_land(copter):
    assert _set_mode(copter, LAND) == ACCEPTED
    _mode(copter, LAND)
    deadline = time.monotonic() + 40.0 / SPEED + 5.0
    while True:
        hb = copter.recv("HEARTBEAT", 5.0, cond=lambda m: m.get_srcComponent() == 1)
        if not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
            break
        assert time.monotonic() < deadline, "never disarmed after LAND"
    assert hb.custom_mode == LAND
    assert _pos(copter).z > -0.2
    assert copter.arm() == mavlink.MAV_RESULT_FAILED  # LAND is not armable
    assert _set_mode(copter, 13) == mavlink.MAV_RESULT_DENIED  # SPORT: not implemented
