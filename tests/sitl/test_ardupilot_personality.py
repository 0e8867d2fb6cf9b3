"""The SITL's ``--autopilot ardupilot`` personality over real UDP with plain pymavlink.

ArduCopter's behaviour as measured on ArduCopter SITL (MEASURED.md): mode numbers in
custom_mode, takeoff only in GUIDED with param7 above home, GUIDED stopping (holding) after
GUID_TIMEOUT without setpoints and staying GUIDED, GUIDED_NOGPS thrust as a climb rate unless
GUID_OPTIONS bit 3 is set. The tests run in file order on one vehicle (a flight).
"""

from __future__ import annotations

import math
import time

import pytest
from mavclient import MavClient
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import running_sitl

from sitl.autopilot.ardupilot import ClimbRateHold, climb_rate_of_thrust

pytestmark = pytest.mark.integration

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
STABILIZE, GUIDED, LOITER, LAND, GUIDED_NOGPS = 0, 4, 5, 9, 20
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


def _pos(client: MavClient):
    """The newest LOCAL_POSITION_NED (older ones still queued in the socket are skipped)."""
    msg = client.recv("LOCAL_POSITION_NED")
    while (nxt := client.conn.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
        if nxt.get_srcSystem() == client.target_system:
            msg = nxt
    return msg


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


def test_guided_nogps_thrust_is_a_climb_rate_by_default(copter):
    copter.conn.mav.set_mode_send(
        copter.target_system, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED_NOGPS
    )
    _mode(copter, GUIDED_NOGPS)
    _stream(copter, 0.5, lambda: copter.send_velocity(0.0, 0.0, -2.0))  # refused in NOGPS
    z0 = _pos(copter).z
    _stream(copter, 2.0, lambda: copter.send_attitude(LEVEL, 0.5))
    assert abs(_pos(copter).z - z0) < 0.15  # 0.5 holds altitude
    _stream(copter, 3.0, lambda: copter.send_attitude(LEVEL, 0.6))
    climb = -_pos(copter).vz
    assert climb == pytest.approx(0.2 * 2.5, abs=0.15)  # (0.6 - 0.5) * 2 * WPNAV_SPEED_UP
    _stream(copter, 2.0, lambda: copter.send_attitude(LEVEL, 0.5))
    assert abs(_pos(copter).vz) < 0.15


def test_guid_options_8_makes_thrust_real_thrust(copter):
    assert _param_set(copter, "GUID_OPTIONS", 8).param_value == 8.0  # a float, as ArduPilot
    _stream(copter, 1.0, lambda: copter.send_attitude(LEVEL, 0.6))
    climb = -_pos(copter).vz
    assert climb > 1.2  # 0.6 against a 0.5 hover thrust: about 2 m/s^2 up, unbounded
    assert _param_set(copter, "GUID_OPTIONS", 0).param_value == 0.0
    _stream(copter, 3.0, lambda: copter.send_attitude(LEVEL, 0.5))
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
