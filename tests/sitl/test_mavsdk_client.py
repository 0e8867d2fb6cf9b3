"""A MAVSDK client (``mavsdk.asyncio``, MAVSDK 4) that nobody here wrote flies the SITL:
connect, arm, take off, offboard attitude and velocity, land."""

from __future__ import annotations

import asyncio
import math

import pytest
from sitl_process import running_sitl

from sitl.truthlog import read_truth_log

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    Attitude,
    OffboardAsync,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.telemetry.telemetry import FlightMode  # noqa: E402

pytestmark = pytest.mark.integration
HOVER_THROTTLE = 1.2 * 9.8 / (4 * 5.88)
SPEED = 4.0


async def _wait(predicate, poll, timeout_s: float, what: str):
    """Poll an async getter until ``predicate`` holds; fail with ``what`` after a timeout."""
    async with asyncio.timeout(timeout_s):
        while True:
            value = await poll()
            if predicate(value):
                return value
            await asyncio.sleep(0.05)
    raise AssertionError(what)  # pragma: no cover


async def _fly(api_port: int) -> dict:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    out: dict = {}
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://0.0.0.0:{api_port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK found no autopilot"
        action, offboard, telemetry = (
            ActionAsync(system),
            OffboardAsync(system),
            TelemetryAsync(system),
        )
        await action.set_takeoff_altitude(2.5)
        await action.arm()
        await action.takeoff()
        pv = await _wait(
            lambda p: p.position.down_m < -2.3,
            telemetry.position_velocity_ned,
            30,
            "never reached the takeoff altitude",
        )
        out["takeoff_down_m"] = pv.position.down_m

        await offboard.set_velocity_ned(VelocityNedYaw(0.8, 0.0, 0.0, 0.0))
        await offboard.start()
        pv = await _wait(
            lambda p: abs(p.velocity.north_m_s - 0.8) < 0.08,
            telemetry.position_velocity_ned,
            15,
            "velocity setpoint not tracked",
        )
        await asyncio.sleep(2.0 / SPEED)
        pv = await telemetry.position_velocity_ned()
        out["velocity_north"] = pv.velocity.north_m_s
        out["mode_during_offboard"] = FlightMode(await telemetry.flight_mode()).name

        thrust = HOVER_THROTTLE / math.cos(math.radians(4.0))
        await offboard.set_attitude(Attitude(4.0, 0.0, 0.0, thrust))  # roll 4 deg: drift east
        att = await _wait(
            lambda a: abs(a.roll_deg - 4.0) < 0.7,
            telemetry.attitude_euler,
            15,
            "attitude setpoint not tracked",
        )
        out["roll_deg"] = att.roll_deg
        await asyncio.sleep(2.0 / SPEED)
        pv = await telemetry.position_velocity_ned()
        out["velocity_east_after_roll"] = pv.velocity.east_m_s

        await offboard.stop()
        await action.land()
        await _wait(lambda armed: not armed, telemetry.armed, 40, "did not disarm after landing")
        out["landed"] = True
    return out


def test_mavsdk_flies_takeoff_offboard_attitude_velocity_land(tmp_path):
    truth = tmp_path / "truth.csv"
    with running_sitl("--no-camera", "--truth-log", str(truth), speed=SPEED) as sitl:
        result = asyncio.run(asyncio.wait_for(_fly(sitl.api_port), 120))
    assert result["takeoff_down_m"] < -2.3
    assert result["velocity_north"] == pytest.approx(0.8, abs=0.1)
    assert result["mode_during_offboard"] == "OFFBOARD"
    assert result["roll_deg"] == pytest.approx(4.0, abs=0.7)
    assert result["velocity_east_after_roll"] > 0.3
    assert result["landed"]
    log = read_truth_log(truth)
    assert max(log["armed"]) == 1 and log["armed"][-1] == 0
    assert min(log["z"]) < -2.3 and max(log["z"]) <= 1e-6
