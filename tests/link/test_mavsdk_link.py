"""The companion's MAVSDK 4 link against the real SITL process over UDP on loopback.

What the link claims is checked from outside: a pymavlink listener on the SITL's GCS link
(18570 + N) reads the autopilot's own ATTITUDE time stamps, its ATTITUDE_TARGET and
POSITION_TARGET_LOCAL_NED (what the autopilot is really following), and what the SITL forwards
from the companion (STATUSTEXT, NAMED_VALUE_FLOAT).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from flightlib import derived_profile, fly
from mavclient import gcs_connection, reassemble_statustexts
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import PROFILE, running_sitl

from companion.link import (
    AttitudeSetpoint,
    ConnectTimeoutError,
    FlightMode,
    LinkClosedError,
    LinkConfig,
    MavlinkLink,
    VelocitySetpoint,
    load_link_config,
    with_instance,
)
from companion.link.factory import make_link
from companion.link.setpoints import quat_from_euler
from companion.link.state import AttitudeSample
from companion.schema import ProfileError
from companion.vision.attitude import AttitudeHistory

pytest.importorskip("mavsdk")
from companion.link.mavsdk_link import YAW_LEAD_S, MavsdkLink, euler_from_quat

pytestmark = pytest.mark.integration
SPEED = 5.0
HOVER_THRUST = 1.2 * 9.8 / (4 * 5.88)  # the SITL quadrotor's hover thrust (0.5)


def link_config(sitl: Any, **kw: Any) -> LinkConfig:
    """The profile's ``link:`` section for this SITL instance on the mavsdk backend."""
    cfg = with_instance(load_link_config(PROFILE), sitl.instance)
    return dataclasses.replace(cfg, backend="mavsdk", **kw)


def run(coro: Any, timeout: float = 60.0) -> Any:
    async def bounded() -> Any:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


class GcsListener:
    """A pymavlink GCS on the SITL's GCS link, collecting (wall s, message) in a thread."""

    def __init__(self, sitl: Any, streams: dict[int, float] | None = None) -> None:
        self.conn = gcs_connection(sitl.instance)
        self.system_id = sitl.system_id
        self.messages: list[tuple[float, Any]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._streams = streams or {}
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        last_beat = 0.0
        requested = False
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_beat > 0.5:  # the SITL replies to peers heard within its timeout
                self.conn.mav.heartbeat_send(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
                )
                last_beat = now
                if not requested:
                    for msg_id, rate in self._streams.items():
                        self.conn.mav.command_long_send(
                            self.system_id, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                            msg_id, 1e6 / rate, 0, 0, 0, 0, 0,
                        )  # fmt: skip
                    requested = True
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is not None and msg.get_type() != "BAD_DATA":
                with self._lock:
                    self.messages.append((time.monotonic(), msg))

    def of(self, kind: str, since: float = 0.0, src: tuple[int, int] | None = None) -> list[Any]:
        with self._lock:
            return [
                m
                for t, m in self.messages
                if t >= since
                and m.get_type() == kind
                and (src is None or (m.get_srcSystem(), m.get_srcComponent()) == src)
            ]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


async def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


# ---------------------------------------------------------------------------------- profile
def test_a_signing_profile_is_refused_for_the_mavsdk_backend(tmp_path: Path):
    key = tmp_path / "key"
    key.write_text("0123456789abcdef" * 4)
    path = derived_profile(tmp_path, {"link.backend": "mavsdk", "link.signing_key_file": str(key)})
    with pytest.raises(ProfileError) as info:
        load_link_config(path)
    assert info.value.key == "link.signing_key_file"
    assert "cannot sign" in str(info.value) and "MAVSDK 4" in str(info.value)
    # The same key on the pymavlink backend, and mavsdk without a key, are fine.
    signed = derived_profile(tmp_path, {"link.signing_key_file": str(key)})
    assert load_link_config(signed).signing_key_file == str(key)
    plain = load_link_config(derived_profile(tmp_path, {"link.backend": "mavsdk"}))
    assert plain.backend == "mavsdk" and plain.watchdog_s == pytest.approx(0.3)
    with pytest.raises(ProfileError, match="backend"):
        load_link_config(derived_profile(tmp_path, {"link.backend": "grpc"}))


def test_the_factory_builds_the_backend_the_profile_names():
    assert type(make_link(LinkConfig())) is MavlinkLink
    link = make_link(LinkConfig(backend="mavsdk"), hover_thrust=0.42)
    assert type(link) is MavsdkLink and link.hover_thrust == 0.42
    assert link.url == "udpin://0.0.0.0:14540"
    serial = MavsdkLink(LinkConfig(backend="mavsdk", url="/dev/ttyUSB0:921600"))
    assert serial.url == "serial:///dev/ttyUSB0:921600"


def test_setpoints_become_mavsdk_offboard_calls_and_holds():
    """Degrees and thrust for set_attitude; velocity with a yaw target for the yaw rate; the
    watchdog's hold levels at the current heading (hover thrust, or the stale vertical one)."""
    link = MavsdkLink(LinkConfig(backend="mavsdk"))
    heading = 0.5
    link.state.attitude = AttitudeSample(0, quat_from_euler(0.02, -0.01, heading))
    roll, pitch, yaw = math.radians(3.0), math.radians(-5.0), math.radians(20.0)
    tilted = AttitudeSetpoint(quat_from_euler(roll, pitch, yaw), 0.1, 0.6)
    method, att = link._mavsdk_setpoint(tilted)
    assert method == "set_attitude"
    assert (att.roll_deg, att.pitch_deg, att.yaw_deg) == pytest.approx((3.0, -5.0, 20.0))
    assert att.thrust_value == pytest.approx(0.6)
    method, vel = link._mavsdk_setpoint(VelocitySetpoint((0.1, -0.2, 0.3), None, 0.2))
    assert method == "set_velocity_ned"
    assert (vel.north_m_s, vel.east_m_s, vel.down_m_s) == pytest.approx((0.1, -0.2, 0.3))
    assert vel.yaw_deg == pytest.approx(math.degrees(heading + 0.2 * YAW_LEAD_S))
    # The acceleration feed-forward MAVSDK cannot send: the velocity error asking for it.
    _, vel = link._mavsdk_setpoint(VelocitySetpoint((0.1, -0.2, 0.3), (0.9, -0.36, 2.0), 0.0))
    gains = link.cfg.mavsdk_velocity_p
    assert gains == (1.8, 1.8, 4.0)  # PX4's MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC defaults
    assert (vel.north_m_s, vel.east_m_s, vel.down_m_s) == pytest.approx((0.6, -0.4, 0.8))
    assert vel.yaw_deg == pytest.approx(math.degrees(heading))

    hold = link._hold_for(tilted)  # no hover thrust given: keep the vertical thrust
    assert euler_from_quat(hold.q) == pytest.approx((0.0, 0.0, heading), abs=1e-9)
    assert hold.thrust == pytest.approx(0.6 * math.cos(roll) * math.cos(pitch))
    assert hold.yaw_rate == 0.0
    link.hover_thrust = 0.5
    assert link._hold_for(tilted).thrust == 0.5
    assert link._hold_for(VelocitySetpoint((1.0, 2.0, 3.0), None, 0.3)) == VelocitySetpoint(
        (0.0, 0.0, 0.0), None, 0.0
    )


# ---------------------------------------------------------------------------------- hover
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


def test_telemetry_on_the_autopilot_clock_and_gcs_messages(hover):
    history = AttitudeHistory(history_us=2_000_000)
    gcs = GcsListener(hover)

    async def scenario():
        link = MavsdkLink(link_config(hover))
        link.add_attitude_sink(history)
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
            assert euler_from_quat(s.attitude.q)[2] == pytest.approx(-0.174, abs=0.01)

            t0_wall, t0_ap = time.monotonic(), s.attitude.time_us
            await asyncio.sleep(1.5)
            wall = time.monotonic() - t0_wall
            ap = (s.attitude.time_us - t0_ap) / 1e6
            # The autopilot's own ATTITUDE stamps (GCS link) against the link's samples now.
            gcs_ms = max(m.time_boot_ms for m in gcs.of("ATTITUDE"))
            lag_us = link.autopilot_time_us() - gcs_ms * 1000
            link.send_statustext(mavlink.MAV_SEVERITY_INFO, "IBVS: mavsdk link says hello")
            link.send_named_value_float("ibvs_e", 0.25)
            src = (hover.system_id, 191)
            await wait_until(
                lambda: gcs.of("STATUSTEXT", src=src) and gcs.of("NAMED_VALUE_FLOAT", src=src),
                3.0,
                "the companion's STATUSTEXT and NAMED_VALUE_FLOAT at the GCS",
            )
            return wall, ap, link.clock.rate, lag_us, len(s.attitude_samples), gcs_ms
        finally:
            await link.close()

    try:
        wall, ap, rate, lag_us, samples, gcs_ms = run(scenario())
    finally:
        gcs.close()
    # Stamps advance at the SITL's pace (5x, or less on a loaded host), not the wall clock's.
    assert 1.3 < ap / wall < 5.5
    assert rate == pytest.approx(ap / wall, rel=0.1)
    assert abs(lag_us) < 200_000  # the link's clock is the autopilot's boot clock
    oldest, newest = history.span_us
    assert newest - oldest >= 1_900_000 and len(history) >= 80  # 50 Hz of autopilot time
    assert samples >= 80
    src = (hover.system_id, 191)
    text = gcs.of("STATUSTEXT", src=src)[0]
    assert text.text.rstrip("\x00") == "IBVS: mavsdk link says hello"
    assert text.severity == mavlink.MAV_SEVERITY_INFO
    nvf = gcs.of("NAMED_VALUE_FLOAT", src=src)[0]
    assert nvf.name.rstrip("\x00") == "ibvs_e" and nvf.value == pytest.approx(0.25)
    assert abs(nvf.time_boot_ms - gcs_ms) < 1000  # stamped with the autopilot's clock (ms)


def test_long_statustexts_reach_the_gcs_in_chunks(hover):
    """MAVSDK's mavlink_direct carries id and chunk_seq: a text over 50 bytes arrives whole
    (the SITL forwards the companion's STATUSTEXT to its GCS link, as an autopilot does)."""
    gcs = GcsListener(hover)
    long_text = "IBVS: disengaged by the GCS: holding and handing back (mavsdk)"
    texts = [long_text, "IBVS: " + "y" * 94, "IBVS: 0.5° off"]  # the degree sign: "?"

    async def scenario():
        link = MavsdkLink(link_config(hover, stream_rates_hz={}))
        try:
            await link.connect()
            for text in texts:
                link.send_statustext(mavlink.MAV_SEVERITY_NOTICE, text)
            src = (hover.system_id, 191)

            def ours() -> list[str]:
                # Only this test's texts: the link reports other things of its own (an ack
                # it saw) that may arrive before them.
                got = reassemble_statustexts(gcs.of("STATUSTEXT", src=src))
                return [t for t in got if t.startswith("IBVS: ")]

            await wait_until(
                lambda: len(ours()) >= 3, 5.0, "three reassembled STATUSTEXTs at the GCS"
            )
            return ours()
        finally:
            await link.close()

    try:
        got = run(scenario())
    finally:
        gcs.close()
    assert got == [long_text, texts[1], "IBVS: 0.5? off"]


def test_close_ends_every_task_and_refuses_later_use(hover):
    async def scenario():
        link = MavsdkLink(link_config(hover, stream_rates_hz={}))
        await link.connect()
        link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))  # streamed; PX4 stays in HOLD
        await link.sleep_autopilot(0.3)
        tasks = {t.get_name() for t in asyncio.all_tasks() if t.get_name().startswith("link.")}
        await link.close()
        await link.close()  # idempotent
        left = [t for t in asyncio.all_tasks() if t.get_name().startswith("link.")]
        with pytest.raises(LinkClosedError):
            link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
        return tasks, left, link.setpoints_sent, link.state.mode

    tasks, left, sent, mode = run(scenario())
    assert {"link.heartbeat", "link.attitude", "link.setpoints", "link.watchdog"} <= tasks
    assert left == []
    assert sent == 1 and mode is FlightMode.HOLD


def test_connect_times_out_naming_the_system_and_closes(hover):
    """Nobody on the port, or the SITL there but another system id: ConnectTimeoutError."""

    async def scenario(cfg: LinkConfig) -> tuple[str, float, bool]:
        link = MavsdkLink(cfg)
        t0 = time.monotonic()
        with pytest.raises(ConnectTimeoutError) as info:
            await link.connect()
        elapsed = time.monotonic() - t0
        with pytest.raises(LinkClosedError):
            link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
        left = [t for t in asyncio.all_tasks() if t.get_name().startswith("link.")]
        return str(info.value), elapsed, left == []

    wrong = link_config(hover, target_system=hover.system_id + 1, connect_timeout_s=0.6)
    nobody = LinkConfig(backend="mavsdk", url="udpin://127.0.0.1:9", connect_timeout_s=0.6)
    for cfg in (wrong, nobody):
        text, elapsed, clean = run(scenario(cfg))
        assert f"system id {cfg.target_system}" in text
        assert 0.5 < elapsed < 3.0 and clean


# ---------------------------------------------------------------------------------- flight
def test_takeoff_offboard_velocity_attitude_watchdog_and_stop():
    """Arm, take off, track a velocity then an attitude fed at 10 Hz like the NMPC, stall the
    caller twice (the watchdog's hold must reach the autopilot), stop streaming (PX4 holds)."""
    streams = {
        mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 20.0,
        mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 20.0,
    }

    async def scenario(sitl, gcs: GcsListener):
        link = MavsdkLink(link_config(sitl), hover_thrust=HOVER_THRUST)
        out: dict[str, Any] = {}
        current: list[Any] = [None]
        last_call_us: list[Any] = [None]

        async def feed() -> None:  # the control loop: a fresh setpoint every 0.1 s
            while True:
                link.set_setpoint(current[0])
                last_call_us[0] = link.autopilot_time_us()
                await link.sleep_autopilot(0.1)

        feeder: asyncio.Task[None] | None = None
        try:
            await link.connect()
            await link.wait_healthy(5.0)
            s = link.state
            assert not s.armed and s.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            await link.arm()
            await link.takeoff(2.5)
            await link.wait_mode(FlightMode.TAKEOFF, 3.0)
            await link.wait_mode(FlightMode.HOLD, 20.0)
            await link.sleep_autopilot(0.5)
            out["takeoff_z"] = s.position_ned[2]

            # Velocity 1 m/s north.
            current[0] = VelocitySetpoint((1.0, 0.0, 0.0))
            link.set_setpoint(current[0])
            feeder = asyncio.create_task(feed())
            await link.start_offboard()
            out["mode_offboard"] = s.mode
            await link.sleep_autopilot(3.0)
            out["velocity"] = s.velocity_ned

            # Stall 1: the velocity setpoint goes stale; the autopilot must get zero velocity.
            holds_before = link.watchdog_holds  # a loaded machine may have stalled the feeder
            feeder.cancel()
            stalled = time.monotonic()
            await link.sleep_autopilot(1.0)
            out["velocity_hold_targets"] = [
                (m.vx, m.vy, m.vz) for m in gcs.of("POSITION_TARGET_LOCAL_NED", since=stalled)
            ]
            await link.sleep_autopilot(1.5)
            out["velocity_after_stall"] = s.velocity_ned
            out["holds_in_velocity_stall"] = link.watchdog_holds - holds_before
            out["mode_after_velocity_stall"] = s.mode

            # Attitude: 5 deg nose down at hover thrust / cos, then stall 2: level hold.
            pitch = math.radians(-5.0)
            yaw = euler_from_quat(s.attitude.q)[2]
            thrust = HOVER_THRUST / math.cos(pitch)
            current[0] = AttitudeSetpoint(quat_from_euler(0.0, pitch, yaw), 0.0, thrust)
            feeder = asyncio.create_task(feed())
            await link.sleep_autopilot(2.0)
            out["pitch"] = euler_from_quat(s.attitude.q)[1]
            out["velocity_attitude"] = s.velocity_ned
            holds_before = link.watchdog_holds  # a loaded machine may have stalled the feeder
            feeder.cancel()
            stalled = time.monotonic()
            stalled_ap = last_call_us[0]  # the caller's last setpoint: staleness counts from it
            await link.sleep_autopilot(1.0)
            out["attitude_targets"] = [
                (link.autopilot_time_us(t) - stalled_ap, m)
                for t, m in gcs.messages
                if t >= stalled and m.get_type() == "ATTITUDE_TARGET"
            ]
            out["holds_in_attitude_stall"] = link.watchdog_holds - holds_before
            out["mode_after_attitude_stall"] = s.mode

            # Stop streaming: MAVSDK must really stop, so PX4's offboard loss (1 s) holds.
            link.stop_streaming()
            stopped_at = link.autopilot_time_us()
            await link.wait_mode(FlightMode.HOLD, 3.0)
            change = s.mode_changes[-1]
            out["held_after_us"] = link.autopilot_time_us(change.local_s) - stopped_at
            out["texts"] = [t.text for t in s.statustexts]
            await link.land()
            await link.wait_mode(FlightMode.LAND, 3.0)
            return out
        finally:
            if feeder is not None:
                feeder.cancel()
            await link.close()

    with running_sitl("--no-camera", *TRUTH_TELEMETRY, speed=SPEED) as sitl:
        gcs = GcsListener(sitl, streams)
        try:
            out = run(scenario(sitl, gcs))
        finally:
            gcs.close()

    assert out["takeoff_z"] == pytest.approx(-2.5, abs=0.2)
    assert out["mode_offboard"] is FlightMode.OFFBOARD
    vn, ve, vd = out["velocity"]
    assert vn == pytest.approx(1.0, abs=0.1) and abs(ve) < 0.1 and abs(vd) < 0.1

    targets = out["velocity_hold_targets"]
    assert targets and targets[0][0] > 0.9  # the stale setpoint first ...
    assert max(abs(c) for c in targets[-1]) < 1e-6  # ... then the hold, at the autopilot
    assert max(abs(c) for c in out["velocity_after_stall"]) < 0.15
    assert out["holds_in_velocity_stall"] == 1  # once per stall, not once per check
    assert out["mode_after_velocity_stall"] is FlightMode.OFFBOARD

    assert out["pitch"] == pytest.approx(math.radians(-5.0), abs=math.radians(1.0))
    assert out["velocity_attitude"][0] > 0.5
    att = out["attitude_targets"]
    tilted = [dt for dt, m in att if euler_from_quat(tuple(m.q))[1] < math.radians(-4.0)]
    level = [(dt, m) for dt, m in att if abs(euler_from_quat(tuple(m.q))[1]) < math.radians(0.5)]
    assert level, "the level hold never reached the autopilot"
    first_level_us = level[0][0]
    assert 0.28e6 < first_level_us < 0.7e6  # watchdog_s = 0.3 s of autopilot time, then sent
    assert all(dt < first_level_us for dt in tilted)  # never the stale tilt again
    assert level[-1][1].thrust == pytest.approx(HOVER_THRUST, abs=0.01)
    assert out["holds_in_attitude_stall"] == 1
    assert out["mode_after_attitude_stall"] is FlightMode.OFFBOARD

    # COM_OF_LOSS_T = 1 s after the last setpoint: nothing was sent after the stop. Seen within
    # the HEARTBEAT period (0.2 s); the last setpoint left up to a period before the stop, and
    # the link's clock estimate errs by tens of ms at this speed.
    assert 0.75e6 < out["held_after_us"] < 2.3e6
    assert any("offboard" in t.lower() for t in out["texts"])


# ---------------------------------------------------------------------------------- paper
@pytest.mark.slow
def test_paper_scenario_converges_on_the_mavsdk_backend(tmp_path: Path):
    res = fly(
        tmp_path,
        profile=derived_profile(tmp_path, {"link.backend": "mavsdk"}),
        # 2x as the pymavlink paper flight: at 4x a loaded 2-core CI host starved the SITL's
        # camera and MAVSDK's server together (frames 0.25 s old) and the target was lost.
        speed=2.0,
        timeout_s=120,
    )
    assert not res.hung, res.notes
    assert res.companion_exit == 0
    assert res.verdict is not None and res.verdict.converged, res.companion
    assert "over MAVSDK" in (tmp_path / "companion.out").read_text()  # the backend flown
    # The daemon's --log-dir .tlog, written by the relay in front of MAVSDK: the SITL's
    # HEARTBEATs and the attitude setpoints the companion flew with.
    kinds: dict[tuple[str, int], int] = {}
    mlog = mavutil.mavlink_connection(str(tmp_path / "companion.tlog"))
    while (msg := mlog.recv_match()) is not None:
        key = (msg.get_type(), msg.get_srcComponent())
        kinds[key] = kinds.get(key, 0) + 1
    assert kinds.get(("HEARTBEAT", 1), 0) >= 2, kinds
    assert kinds.get(("SET_ATTITUDE_TARGET", 191), 0) > 20, kinds
