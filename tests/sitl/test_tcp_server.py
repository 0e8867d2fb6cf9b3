"""``sitl --tcp-port``: the API link served as a MAVLink byte stream on TCP, as ArduPilot SITL
serves SERIAL0 on 5760, read by plain sockets and pymavlink's TCP client."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink
from sitl_process import PROFILE, ROOT, running_sitl

pytestmark = pytest.mark.integration


def _port(sitl) -> int:
    return int(sitl.ready["tcp"].rsplit(":", 1)[1])


class Reader:
    """MAVLink messages off a raw TCP socket, frames split wherever the reads split them."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.pending: list = []

    def recv(self, kind: str, timeout: float = 5.0):
        deadline = time.monotonic() + timeout
        self.sock.settimeout(0.2)
        while time.monotonic() < deadline:
            while self.pending:
                msg = self.pending.pop(0)
                if msg.get_type() == kind:
                    return msg
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            if not data:
                raise AssertionError("the SITL closed the connection")
            self.pending.extend(self.parser.parse_buffer(data) or [])
        raise AssertionError(f"no {kind} within {timeout} s")


def test_clients_get_the_stream_and_commands_are_answered_on_their_connection():
    with running_sitl("--no-camera", "--tcp-port", "0", speed=5.0) as sitl:
        port = _port(sitl)
        one = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        two = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        r1, r2 = Reader(one), Reader(two)
        hb = r1.recv("HEARTBEAT")
        assert hb.get_srcSystem() == sitl.system_id and hb.autopilot == 12
        assert r2.recv("HEARTBEAT").get_srcSystem() == sitl.system_id
        # A COMMAND_LONG written a byte at a time: the SITL's parser keeps the stream's state.
        gcs = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
        frame = gcs.command_long_encode(
            sitl.system_id, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0,
        ).pack(gcs)  # fmt: skip
        for i in range(len(frame)):
            one.sendall(frame[i : i + 1])
            time.sleep(0.002)
        ack = r1.recv("COMMAND_ACK")
        assert ack.command == mavlink.MAV_CMD_REQUEST_MESSAGE
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert r1.recv("AUTOPILOT_VERSION").get_srcSystem() == sitl.system_id
        one.close()
        # The other client is unaffected, and a new connection is served again.
        assert r2.recv("HEARTBEAT") is not None
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", dialect="common")
        assert conn.wait_heartbeat(timeout=5) is not None
        conn.close()
        two.close()
        summary = sitl.stop()
    assert summary is not None
    assert summary["tcp"]["messages"] >= 1 and summary["tcp"]["bad_data"] == 0
    reasons = summary["tcp"]["reasons"]  # each closed client noticed, whichever way first
    ends = ("client closed", "client gone", "client reset")
    assert sum(reasons.get(r, 0) for r in ends) >= 2, reasons  # the last one maybe at exit


def test_the_tcp_port_follows_the_instance_and_is_checked():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        base = s.getsockname()[1] - 3
    with running_sitl("--no-camera", "--tcp-port", str(base), instance=3) as sitl:
        assert sitl.ready["tcp"] == f"tcp 0.0.0.0:{base + 3}"
        conn = socket.create_connection(("127.0.0.1", base + 3), timeout=5.0)
        assert Reader(conn).recv("HEARTBEAT").get_srcSystem() == 4
        conn.close()
    bad = subprocess.run(
        [sys.executable, "-m", "sitl", "--profile", str(PROFILE), "--tcp-port", "70000"],
        cwd=ROOT, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert bad.returncode == 2 and "--tcp-port" in bad.stderr
