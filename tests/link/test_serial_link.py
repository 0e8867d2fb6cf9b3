"""The link over a serial port: a pseudo-terminal stands in for /dev/ttyAMA0, with a small
autopilot peer on its other end that sends a HEARTBEAT and answers commands."""

from __future__ import annotations

import asyncio
import os
import termios
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.link import LinkConfig, LinkConfigError, MavlinkLink
from companion.link.transport import SerialTransport, termios_baud
from companion.link.url import SerialUrl


class PtyAutopilot:
    """The far end of a pty speaking MAVLink as system 1, component 1."""

    def __init__(self, master: int) -> None:
        self.master = master
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.received: list = []

    def send(self, msg, split: bool = False) -> None:
        buf = msg.pack(self.mav)
        if split:  # one frame over two reads: the stream parser must keep its state
            os.write(self.master, buf[:5])
            time.sleep(0.01)
            os.write(self.master, buf[5:])
        else:
            os.write(self.master, buf)

    def readable(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except OSError:
            return
        for msg in self.parser.parse_buffer(data) or []:
            self.received.append(msg)
            if msg.get_type() == "COMMAND_LONG":
                self.send(
                    self.mav.command_ack_encode(
                        msg.command, mavlink.MAV_RESULT_DENIED, 0, 0, msg.get_srcSystem(), 191
                    )
                )


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    yield master, path
    os.close(master)
    os.close(slave)


def test_termios_baud_rates():
    assert termios_baud(921600) == termios.B921600
    assert termios_baud(57600) == termios.B57600
    with pytest.raises(LinkConfigError, match="baud rate 123 not supported"):
        termios_baud(123)


def test_link_over_a_serial_port(pty_pair):
    master, path = pty_pair
    peer = PtyAutopilot(master)

    async def scenario():
        loop = asyncio.get_running_loop()
        loop.add_reader(master, peer.readable)
        cfg = LinkConfig(
            url=f"serial://{path}:921600",
            stream_rates_hz={},
            command_timeout_s=0.5,
            command_retries=0,
        )
        link = MavlinkLink(cfg)
        try:
            await link.open()
            peer.send(peer.mav.heartbeat_encode(2, 12, 129, 50593792, 4), split=True)
            await link.connect()
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
            try:
                attrs = termios.tcgetattr(fd)
            finally:
                os.close(fd)
            result = await link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            link.send_statustext(mavlink.MAV_SEVERITY_INFO, "hello over serial")
            link.send_named_value_float("solve_ms", 0.75)
            await asyncio.sleep(0.1)
            return link.state.mode_label, link.state.armed, result, attrs
        finally:
            loop.remove_reader(master)
            await link.close()

    label, armed, result, attrs = asyncio.run(asyncio.wait_for(scenario(), 10))
    assert (label, armed) == ("AUTO.LOITER", True)
    assert result == mavlink.MAV_RESULT_DENIED
    assert attrs[4] == termios.B921600 and not attrs[3] & termios.ICANON  # raw, 921600
    kinds = [m.get_type() for m in peer.received]
    assert "HEARTBEAT" in kinds and "STATUSTEXT" in kinds
    nvf = next(m for m in peer.received if m.get_type() == "NAMED_VALUE_FLOAT")
    assert (nvf.name, nvf.value) == ("solve_ms", 0.75)
    hb = next(m for m in peer.received if m.get_type() == "HEARTBEAT")
    assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER and hb.get_srcComponent() == 191


def test_serial_transport_missing_device():
    async def scenario():
        await SerialTransport(SerialUrl("/dev/does-not-exist", 57600)).open(lambda d, a: None)

    with pytest.raises(LinkConfigError, match="cannot open"):
        asyncio.run(scenario())
