"""What the link sends ArduCopter instead of PX4's setpoints (pure functions, no SITL).

Type mask 7 for attitude (ArduCopter drops 3), velocity lines instead of the velocity due with
the feed-forward, BRAKE as the hold, GUID_OPTIONS bits 3 and 4.
"""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.control.setpoints import attitude_target
from companion.link.arducopter import (
    VelocityLine,
    velocity_line,
    with_companion_bits,
)
from companion.link.config import LinkConfig
from companion.link.modes import ArduCopterModes, AutoModes, FlightMode, modes_for
from companion.link.setpoints import (
    ATTITUDE_ONLY_TYPE_MASK,
    ATTITUDE_TYPE_MASK,
    AttitudeSetpoint,
    VelocitySetpoint,
    encode_setpoint,
)
from companion.rotations import yaw_of
from companion.schema import ProfileError, build
from companion.servo import setpoint_for


def test_attitude_mask_7_carries_the_yaw_in_the_quaternion():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    a = attitude_target([0.5, -0.3, 0.2], 0.4, 1.0, 0.1, 0.5)
    assert yaw_of(a.q) == pytest.approx(1.0 + 0.4 * 0.1)  # psi_d = psi + psidot delta
    sp = AttitudeSetpoint(a.q, a.yaw_rate, a.thrust_normalized)
    msg = encode_setpoint(mav, sp, 1000, 1, 1, ATTITUDE_ONLY_TYPE_MASK)
    assert msg.type_mask == 7
    assert msg.body_yaw_rate == 0.0  # ignored: no stale rate on the wire
    assert list(msg.q) == pytest.approx(list(a.q))
    px4 = encode_setpoint(mav, sp, 1000, 1, 1)
    assert px4.type_mask == ATTITUDE_TYPE_MASK == 3
    assert px4.body_yaw_rate == pytest.approx(0.4)


def test_velocity_line_lands_on_the_velocity_due():
    sp = VelocitySetpoint((0.3, 0.0, 0.0), (2.0, 0.0, 0.0), 0.1, due_in_s=0.1)
    line = velocity_line(sp, None, 0.0)
    assert line is not None
    assert line.start == pytest.approx((0.1, 0.0, 0.0))  # the velocity of the moment
    half = line.at(0.05)
    assert half.v_ned == pytest.approx((0.2, 0.0, 0.0))
    assert half.accel_ned == pytest.approx((2.0, 0.0, 0.0))
    assert half.yaw_rate == 0.1
    after = line.at(0.2)
    assert after.v_ned == (0.3, 0.0, 0.0)
    assert after.accel_ned is None  # a stale setpoint holds its velocity


def test_next_line_starts_where_the_last_one_is():
    first = VelocityLine((0.0, 0.0, 0.0), (0.4, 0.0, 0.0), 0.1, 0.0)
    # The NMPC measured less than its plan (the vehicle lags): its next velocity is lower than
    # a restart from the measurement plus the feed-forward would make it.
    sp = VelocitySetpoint((0.49, 0.0, 0.0), (2.25, 0.0, 0.0), 0.0, due_in_s=0.1)
    line = velocity_line(sp, first, 0.1)
    assert line is not None
    assert line.start == pytest.approx((0.4, 0.0, 0.0))
    assert line.at(0.0).accel_ned == pytest.approx((0.9, 0.0, 0.0))  # the line's slope
    # Every velocity sent lies between two the NMPC asked for: the bound holds.
    speeds = [line.at(k * 0.01).v_ned[0] for k in range(15)]
    assert max(speeds) <= 0.49 + 1e-12
    # Mid-line, a new setpoint starts from the point reached.
    again = velocity_line(sp, line, 0.05)
    assert again is not None and again.start[0] == pytest.approx(0.445)


def test_setpoints_without_a_due_time_go_out_as_they_are():
    assert velocity_line(VelocitySetpoint((0.1, 0.0, 0.0)), None, 0.0) is None
    no_due = VelocitySetpoint((0.1, 0.0, 0.0), (1.0, 0.0, 0.0))
    assert velocity_line(no_due, None, 0.0) is None


def test_servo_velocity_setpoints_carry_the_interval():
    import numpy as np

    x = np.zeros(8)
    x[4:7] = (0.2, 0.0, 0.0)
    sp = setpoint_for(np.array([1.0, 0.0, 0.0, 0.0]), x, 0.0, "velocity", 0.1, 0.5)
    assert isinstance(sp, VelocitySetpoint)
    assert sp.due_in_s == 0.1
    assert sp.v_ned == pytest.approx((0.3, 0.0, 0.0))
    with pytest.raises(ValueError, match="due_in_s"):
        VelocitySetpoint((0.0, 0.0, 0.0), None, 0.0, due_in_s=-1.0)


def test_guid_options_companion_bits_keep_the_others():
    assert with_companion_bits(0) == 24
    assert with_companion_bits(5) == 29
    assert with_companion_bits(24) == 24


def test_hold_is_brake_by_default_and_loiter_on_request():
    brake = ArduCopterModes()
    assert brake.set_mode_params(FlightMode.HOLD)[1] == 17.0
    assert brake.decode(17) is FlightMode.HOLD
    assert brake.decode(5) is FlightMode.HOLD  # a pilot's LOITER is a hold too
    assert brake.label(17) == "BRAKE"
    loiter = modes_for("arducopter", "loiter")
    assert loiter.set_mode_params(FlightMode.HOLD)[1] == 5.0
    auto = AutoModes()
    auto.select(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert auto.set_mode_params(FlightMode.HOLD)[1] == 17.0
    auto = modes_for("auto", "loiter")
    auto.select(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)  # type: ignore[union-attr]
    assert auto.set_mode_params(FlightMode.HOLD)[1] == 5.0
    assert modes_for("px4", "loiter").set_mode_params(FlightMode.HOLD) == (1.0, 4.0, 3.0)


def test_profile_key_arducopter_hold():
    assert build(LinkConfig, {"arducopter_hold": "loiter"}, "link").arducopter_hold == "loiter"
    assert build(LinkConfig, {}, "link").arducopter_hold == "brake"
    with pytest.raises(ProfileError, match="arducopter_hold"):
        build(LinkConfig, {"arducopter_hold": "althold"}, "link")
