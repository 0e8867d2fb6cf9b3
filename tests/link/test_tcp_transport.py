"""``tcp://`` link URLs and the TCP client transport, against real sockets on loopback.

The transport must connect in the background, deliver a byte stream (frames split anywhere),
reconnect when the server closes or goes silent, drop what it cannot send, and close cleanly.
"""

from __future__ import annotations

import asyncio
import dataclasses
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.link import LinkConfig, MavlinkLink, with_instance
from companion.link.errors import ConnectTimeoutError, LinkConfigError
from companion.link.mavsdk_link import mavsdk_url
from companion.link.transport import TcpTransport, make_transport
from companion.link.url import TcpUrl, offset_port, parse_url


def test_tcp_urls_parse_and_offset():
    assert parse_url("tcp://127.0.0.1:5760") == TcpUrl("127.0.0.1", 5760)
    assert parse_url("tcpout://10.0.0.2:5762") == TcpUrl("10.0.0.2", 5762)  # MAVSDK's word
    assert str(TcpUrl("localhost", 5760)) == "tcp://localhost:5760"
    assert offset_port(TcpUrl("h", 5760), 3) == TcpUrl("h", 5763)
    with pytest.raises(LinkConfigError, match="HOST:PORT"):
        parse_url("tcp://5760")
    with pytest.raises(LinkConfigError, match="tcp"):
        parse_url("tcpin://0.0.0.0:5760")  # the companion is the client
    cfg = with_instance(dataclasses.replace(LinkConfig(), url="tcp://127.0.0.1:5760"), 2)
    assert cfg.url == "tcp://127.0.0.1:5762" and cfg.target_system == 3
    assert isinstance(make_transport(cfg.parsed_url), TcpTransport)
    assert mavsdk_url(cfg) == "tcpout://127.0.0.1:5762"


class Server:
    """A TCP server on loopback that records what it reads and can write, close, stall."""

    def __init__(self) -> None:
        self.received = bytearray()
        self.writers: list[asyncio.StreamWriter] = []
        self.accepted = 0
        self.server: asyncio.Server | None = None
        self.port = 0

    async def start(self, port: int = 0) -> None:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", port)
        self.port = self.server.sockets[0].getsockname()[1]

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.accepted += 1
        self.writers.append(writer)
        try:
            while data := await reader.read(4096):
                self.received += data
        except ConnectionError:
            pass

    def write(self, data: bytes) -> None:
        for w in self.writers:
            if not w.is_closing():
                w.write(data)

    def drop_clients(self) -> None:
        for w in self.writers:
            w.close()
        self.writers.clear()

    async def stop(self) -> None:
        self.drop_clients()
        assert self.server is not None
        self.server.close()
        await self.server.wait_closed()


async def until(predicate, timeout_s: float = 3.0) -> None:
    """Poll ``predicate`` (state of sockets and tasks: nothing to wait on) until it holds."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            raise TimeoutError("condition not met")
        await asyncio.sleep(0.01)


def test_stream_both_ways_and_reconnect_after_the_server_drops_us():
    async def scenario() -> None:
        server = Server()
        await server.start()
        got = bytearray()
        t = TcpTransport(TcpUrl("127.0.0.1", server.port), retry_s=0.05, retry_max_s=0.1)
        assert not t.send(b"early")  # not connected yet: dropped, not queued
        await t.open(lambda data, addr: got.extend(data))
        await until(lambda: t.connected)
        assert t.send(b"hello")
        await until(lambda: bytes(server.received) == b"hello")
        server.write(b"abc")
        server.write(b"def")  # one stream: the reads need not match the writes
        await until(lambda: bytes(got) == b"abcdef")
        server.drop_clients()
        await until(lambda: t.connections == 2)  # reconnected by itself
        assert t.last_error == "closed by the peer"
        assert t.send(b"again")
        await until(lambda: bytes(server.received).endswith(b"again"))
        t.close()
        await t.wait_closed()
        assert not t.connected and not t.send(b"late")
        await server.stop()

    asyncio.run(asyncio.wait_for(scenario(), 20.0))


def test_a_silent_server_is_given_up_and_retried():
    async def scenario() -> None:
        server = Server()
        await server.start()
        t = TcpTransport(TcpUrl("127.0.0.1", server.port), idle_timeout_s=0.3, retry_s=0.05)
        await t.open(lambda data, addr: None)
        await until(lambda: t.connected)
        await until(lambda: t.connections >= 2, 3.0)  # every read is bounded
        assert t.last_error is not None and "nothing received" in t.last_error
        t.close()
        await t.wait_closed()
        await server.stop()

    asyncio.run(asyncio.wait_for(scenario(), 20.0))


def test_nobody_listening_retries_until_the_server_comes():
    async def scenario() -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        t = TcpTransport(TcpUrl("127.0.0.1", port), retry_s=0.05, retry_max_s=0.1)
        await t.open(lambda data, addr: None)
        await until(lambda: t.errors >= 2)
        assert "connect" in (t.last_error or "")
        server = Server()
        await server.start(port)
        await until(lambda: t.connected)
        t.close()
        await t.wait_closed()
        await server.stop()

    asyncio.run(asyncio.wait_for(scenario(), 20.0))


def test_the_link_parses_frames_split_anywhere_and_names_the_tcp_error():
    """A HEARTBEAT written a byte at a time is one message; with nobody listening the
    connect timeout says why."""

    async def scenario() -> None:
        server = Server()
        await server.start()
        cfg = dataclasses.replace(
            LinkConfig(), url=f"tcp://127.0.0.1:{server.port}", connect_timeout_s=3.0
        )
        link = MavlinkLink(cfg)
        await link.open()
        await until(lambda: server.accepted == 1)
        await until(lambda: server.writers and server.writers[0].transport is not None)
        ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        frame = ap.heartbeat_encode(2, 12, 0, 0, 3).pack(ap)
        for i in range(len(frame)):
            server.write(frame[i : i + 1])
            await asyncio.sleep(0.001)
        await until(lambda: link.state.last_heartbeat_local_s is not None)
        assert link.state.counters.bad_data == 0 and link.state.autopilot_type == 12
        await until(lambda: len(server.received) > 0)  # our HEARTBEAT went out on the stream
        parsed = mavlink.MAVLink(None).parse_buffer(bytes(server.received))
        assert parsed and parsed[0].get_type() == "HEARTBEAT"
        await link.close()
        await server.stop()

        nobody = MavlinkLink(dataclasses.replace(cfg, connect_timeout_s=0.5))
        with pytest.raises(ConnectTimeoutError, match="last: connect"):
            await nobody.connect()
        await nobody.close()

    asyncio.run(asyncio.wait_for(scenario(), 20.0))
