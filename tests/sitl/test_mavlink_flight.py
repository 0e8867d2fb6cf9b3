"""Fly the SITL from the ground with pymavlink: arm, take off, offboard velocity and attitude,
land; and the same with MAVLink 2 signing switched on."""

from __future__ import annotations

import math

import pytest
from mavclient import PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_OFFBOARD, MavClient, px4_mode
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import running_sitl

from sitl.autopilot.quat import from_euler as quat_from_euler

pytestmark = pytest.mark.integration
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
HOVER_THROTTLE = 1.2 * 9.8 / (4 * 5.88)


def stream_for(client: MavClient, sim_seconds: float, send) -> object:
    """Call ``send()`` at about 20 Hz of sim time for ``sim_seconds``; return the last LPN."""
    start = client.recv("ATTITUDE").time_boot_ms
    next_send = start
    while True:
        msg = client.recv(["ATTITUDE", "LOCAL_POSITION_NED"])
        if msg.get_type() == "ATTITUDE":
            if msg.time_boot_ms >= next_send:
                send()
                next_send = msg.time_boot_ms + 50
            if msg.time_boot_ms - start >= sim_seconds * 1000:
                return client.recv("LOCAL_POSITION_NED")


def test_pymavlink_client_flies_takeoff_offboard_and_land(tmp_path):
    truth = tmp_path / "truth.csv"
    with running_sitl("--no-camera", "--truth-log", str(truth), speed=5.0) as sitl:
        client = MavClient(sitl.api_port, sitl.system_id)
        client.wait_heartbeat()
        assert client.recv("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        assert client.arm() == ACCEPTED
        assert client.wait_heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert client.takeoff() == ACCEPTED  # NaN altitude: MIS_TAKEOFF_ALT (3 m in the profile)
        client.recv("LOCAL_POSITION_NED", timeout=20, cond=lambda m: m.z < -2.9)
        client.wait_mode(PX4_AUTO_LOITER, timeout=20)
        assert client.recv("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_IN_AIR

        # Velocity setpoints: 1 m/s north.
        stream_for(client, 1.0, lambda: client.send_velocity(1.0, 0.0, 0.0))
        assert client.set_mode(PX4_OFFBOARD) == ACCEPTED
        lpn = stream_for(client, 4.0, lambda: client.send_velocity(1.0, 0.0, 0.0))
        # The mode of the heartbeats seen while streaming: waiting for the next one (1 Hz)
        # could stop the setpoints for a whole COM_OF_LOSS_T (1 s) and trip the failsafe.
        assert px4_mode(client.last_heartbeat.custom_mode) == PX4_OFFBOARD
        assert lpn.vx == pytest.approx(1.0, abs=0.1)
        assert abs(lpn.vy) < 0.1 and abs(lpn.vz) < 0.1

        # Attitude setpoints: level, then 5 deg nose down (pitch < 0 flies north in FRD/NED).
        q = quat_from_euler(0.0, math.radians(-5.0), 0.0)
        stream_for(
            client, 2.0, lambda: client.send_attitude(q, HOVER_THROTTLE / math.cos(math.radians(5)))
        )
        att = client.recv("ATTITUDE")
        assert att.pitch == pytest.approx(math.radians(-5.0), abs=math.radians(1.0))
        lpn = client.recv("LOCAL_POSITION_NED")
        assert lpn.vx > 1.0  # kept accelerating north
        assert abs(lpn.vz) < 0.3

        assert client.command(mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
        client.wait_mode(PX4_AUTO_LAND)
        hb = client.recv(
            "HEARTBEAT",
            timeout=30,
            cond=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
        )
        assert hb is not None
        client.close()
    rows = truth.read_text().splitlines()
    assert rows[0].startswith("t,x,y,z")
    z = [float(r.split(",")[3]) for r in rows[1:]]
    assert min(z) < -2.9 and max(z) <= 1e-6  # flew, and never went through the ground


def test_signing_rejects_unsigned_commands(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("ibvs test passphrase\n")
    with running_sitl("--no-camera", "--signing-key", str(key_file), speed=5.0) as sitl:
        unsigned = MavClient(sitl.api_port, sitl.system_id)
        unsigned.wait_heartbeat()  # heartbeats are signed by the SITL, and parse anyway
        unsigned.conn.mav.command_long_send(
            sitl.system_id, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
        with pytest.raises(TimeoutError):
            unsigned.recv("COMMAND_ACK", timeout=1.5)
        assert not unsigned.wait_heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        unsigned.close()

        import hashlib

        signed = MavClient(sitl.api_port, sitl.system_id)
        signed.conn.setup_signing(
            hashlib.sha256(b"ibvs test passphrase").digest(), sign_outgoing=True
        )
        signed.wait_heartbeat()
        assert signed.arm() == ACCEPTED
        signed.close()
        summary = sitl.stop()
    assert summary is not None
    assert summary["api"]["bad_signature"] >= 1


def test_camera_component_advertises_its_stream():
    with running_sitl(speed=2.0) as sitl:
        client = MavClient(sitl.api_port, sitl.system_id)
        client.recv(
            "HEARTBEAT",
            cond=lambda m: m.get_srcComponent() == 100 and m.type == mavlink.MAV_TYPE_CAMERA,
        )
        result = client.command(
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION,
            component=100,
        )
        assert result == ACCEPTED
        info = client.recv("CAMERA_INFORMATION")
        assert (info.resolution_h, info.resolution_v) == (648, 486)
        assert info.focal_length == pytest.approx(2.8)
        client.command(
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION,
            component=100,
        )
        video = client.recv("VIDEO_STREAM_INFORMATION")
        assert str(sitl.frame_port) in video.uri
        client.close()
