"""The companion's pymavlink link against the SITL's ``--autopilot ardupilot`` personality.

``link.autopilot: auto`` must pick ArduCopter from the HEARTBEAT; OFFBOARD means GUIDED for
velocity setpoints and GUIDED_NOGPS for attitude ones (both decode as FlightMode.OFFBOARD);
takeoff goes through GUIDED; GUID_OPTIONS bits 3 and 4 are set on connect so our thrust is
thrust and our velocity is flown as velocity; the hold is BRAKE; velocity setpoints with a
feed-forward are sent as velocity lines, which keep the vehicle within the NMPC's bound.
"""

from __future__ import annotations

import asyncio
import dataclasses

import pytest
from arducopter_guided import V_MAX, flights
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import PROFILE, running_sitl

from companion.link import (
    AttitudeSetpoint,
    FlightMode,
    LinkConfig,
    MavlinkLink,
    VelocitySetpoint,
    load_link_config,
    with_instance,
)
from companion.link.arducopter import thrust_is_thrust, with_thrust_bit
from companion.link.modes import ArduCopterModes, AutoModes, Px4Modes
from companion.link.setpoints import quat_from_euler

pytestmark = pytest.mark.integration
SPEED = 5.0
HOVER_THRUST = 0.5  # the SITL quadrotor's (1.2 kg, 4 x 5.88 N)


def link_config(sitl, **kw) -> LinkConfig:
    base = dataclasses.replace(load_link_config(PROFILE), autopilot="auto")
    return dataclasses.replace(with_instance(base, sitl.instance), **kw)


def run(coro, timeout: float = 60.0):
    async def bounded():
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def test_auto_modes_follow_the_heartbeat_autopilot():
    modes = AutoModes()
    assert isinstance(modes.inner, Px4Modes)
    modes.select(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert modes.name == "arducopter"
    assert modes.decode(20) is FlightMode.OFFBOARD
    assert modes.decode(5) is FlightMode.HOLD
    modes.select(mavlink.MAV_AUTOPILOT_PX4)
    assert modes.decode(393216) is FlightMode.OFFBOARD
    copter = ArduCopterModes()
    assert copter.offboard_params(attitude=True)[1] == 20.0
    assert copter.offboard_params(attitude=False)[1] == 4.0


def test_guid_options_bit_3_keeps_the_other_bits():
    assert with_thrust_bit(0) == 8
    assert with_thrust_bit(5) == 13
    assert with_thrust_bit(8) == 8
    assert thrust_is_thrust(13) and not thrust_is_thrust(5)


def test_ground_to_guided_velocity_then_nogps_attitude_then_land():
    with running_sitl("--no-camera", "--autopilot", "ardupilot", speed=SPEED) as sitl:

        async def scenario():
            link = MavlinkLink(link_config(sitl))
            try:
                await link.connect()
                await link.wait_healthy(5.0)
                assert link.modes.name == "arducopter"
                assert link.state.autopilot_type == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
                assert link.state.mode_label == "STABILIZE"
                assert link.thrust_is_thrust is True
                assert await link.get_param("GUID_OPTIONS") == 24.0  # bits 3 and 4
                await link.arm()
                await link.takeoff(2.0)  # GUIDED, climb, then BRAKE like PX4's takeoff
                assert link.state.mode is FlightMode.HOLD
                assert link.state.mode_label == "BRAKE"
                assert -link.state.position_ned[2] > 1.85

                link.set_setpoint(VelocitySetpoint((1.0, 0.0, 0.0)))
                await link.start_offboard()
                assert link.state.mode_label == "GUIDED"
                x0 = link.state.position_ned[0]
                await asyncio.sleep(2.0 / SPEED)
                assert link.state.velocity_ned[0] > 0.6
                assert link.state.position_ned[0] - x0 > 0.6

                # An attitude setpoint while in GUIDED: the link switches to GUIDED_NOGPS by
                # itself (the daemon primes and holds with velocity whatever its output).
                level = quat_from_euler(0.0, 0.0, 0.0)
                link.set_setpoint(AttitudeSetpoint(level, 0.0, 0.5))
                await link._wait_for(lambda: link.state.mode_label == "GUIDED_NOGPS", 2.0)
                link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
                await link._wait_for(lambda: link.state.mode_label == "GUIDED", 2.0)

                # Attitude output from a hold: start_offboard picks GUIDED_NOGPS; our hover
                # thrust holds altitude (thrust is thrust; a climb-rate reading of 0.5 would
                # also hold, so lean on 0.55 below).
                await link.hold()
                assert link.state.mode_label == "BRAKE"
                link.set_setpoint(AttitudeSetpoint(level, 0.0, 0.5))
                await asyncio.sleep(0.3 / SPEED)
                assert link.state.mode_label == "BRAKE"  # not engaged: no switch by itself
                await link.start_offboard()
                assert link.state.mode_label == "GUIDED_NOGPS"
                assert link.state.mode is FlightMode.OFFBOARD
                z0 = link.state.position_ned[2]
                await asyncio.sleep(1.0 / SPEED)
                assert abs(link.state.position_ned[2] - z0) < 0.3
                link.set_setpoint(AttitudeSetpoint(level, 0.0, 0.55))
                await asyncio.sleep(1.5 / SPEED)
                # real thrust 0.55 / 0.5: about 1 m/s^2 up, more than 0.25 m/s climb-rate cap
                assert -link.state.velocity_ned[2] > 0.6
                link.stop_streaming()
                await link.hold()
                await link.land()
                await link.wait_mode(FlightMode.LAND, 3.0)
            finally:
                await link.close()

        run(scenario(), timeout=60.0)


def test_velocity_lines_keep_the_bound_the_feed_forward_broke():
    """The measured failure, reproduced: the velocity due with the feed-forward flies about
    twice the 0.49 m/s bound (ArduCopter integrates the feed-forward); the link's velocity
    lines keep it. At half the other tests' speed: the stand-in outer loop closes every 0.1 s
    of autopilot time, which a loaded suite host stretched at 5x (one failure in a suite run)."""
    with running_sitl("--no-camera", "--autopilot", "ardupilot", speed=SPEED / 2) as sitl:
        res = run(flights(sitl, ("end+ff", "line"), 8.0), timeout=120.0)
    cap = float(V_MAX[0])
    assert res["end+ff"]["peak_speed_m_s"] > 1.4 * cap, res
    assert res["line"]["peak_speed_m_s"] < 1.15 * cap, res  # 0.50-0.53 m/s measured
    assert res["line"]["overshoot_m"] < 0.25, res


def test_loiter_hold_sinks_without_a_pilot_and_brake_does_not():
    """ArduCopter's LOITER flies the RC throttle stick as a climb rate; the SITL's RC, like
    ArduPilot SITL's, holds it low. Handing back in LOITER loses height, in BRAKE it does not."""
    with running_sitl("--no-camera", "--autopilot", "ardupilot", speed=SPEED) as sitl:

        async def hold_for(hold: str) -> float:
            link = MavlinkLink(link_config(sitl, arducopter_hold=hold))
            try:
                await link.connect()
                await link.wait_healthy(5.0)
                if not link.state.armed:
                    await link.arm()
                    await link.takeoff(3.0)
                link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
                await link.start_offboard()
                await link.sleep_autopilot(1.0)
                z0 = link.state.position_ned[2]
                link.stop_streaming()
                assert await link.hand_back() is None
                assert link.state.mode_label == hold.upper()
                await link.sleep_autopilot(1.0)
                return link.state.position_ned[2] - z0  # NED: > 0 is a loss of height
            finally:
                await link.close()

        assert run(hold_for("brake")) < 0.1
        assert run(hold_for("loiter")) > 0.5
