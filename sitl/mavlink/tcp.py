"""A MAVLink link served on a TCP port, as ArduPilot SITL serves SERIAL0 on 5760.

The SITL listens on ``0.0.0.0:PORT``; every client that connects gets the link's byte stream
(the same messages to each) and its own parser for what it sends, which is a stream: frames
may arrive split over reads, so the parser is never reset between them. Everything is
non-blocking and polled once per tick like the UDP links; a client whose unsent data grows
past ``MAX_PENDING`` bytes (it stopped reading) is dropped rather than buffered without bound,
and may connect again. The interface is :class:`sitl.mavlink.udp.UdpLink`'s.
"""

from __future__ import annotations

import contextlib
import errno
import socket
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from sitl.mavlink.udp import LinkCounters

MAX_PENDING = 256 * 1024  # bytes queued for one client before it is dropped
MAX_READS_PER_POLL = 64  # recv() calls per client per poll (a flood cannot stall the tick)
MAX_CLIENTS = 8


class _Sink:
    def __init__(self, link: TcpServerLink) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link.send_raw(buf)


@dataclass
class _Client:
    sock: socket.socket
    addr: tuple[str, int]
    rx: mavlink.MAVLink
    pending: bytearray = field(default_factory=bytearray)


class TcpServerLink:
    """A MAVLink 2 link to every client of a TCP server socket (``name`` as in logs)."""

    def __init__(self, name: str, port: int, system_id: int) -> None:
        self.name = name
        self.system_id = system_id
        self.counters = LinkCounters()
        self.muted = False  # a simulated link cut: nothing sent, input dropped
        self.accepted = 0
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listen.bind(("0.0.0.0", port))
            self._listen.listen(MAX_CLIENTS)
        except OSError as exc:
            self._listen.close()
            raise OSError(
                exc.errno, f"{name} link: cannot listen on TCP port {port}: {exc.strerror}"
            ) from None
        self._listen.setblocking(False)
        self.local_port = self._listen.getsockname()[1]
        self.remote = ("tcp clients", self.local_port)
        self._clients: list[_Client] = []
        self._senders: dict[int, mavlink.MAVLink] = {}
        self._signing_key: bytes | None = None
        self._link_id = 0

    @property
    def clients(self) -> int:
        return len(self._clients)

    def fileno(self) -> int:
        return self._listen.fileno()

    def filenos(self) -> list[int]:
        """The listening socket and every client's (what a select() should wait on)."""
        return [self._listen.fileno(), *(c.sock.fileno() for c in self._clients)]

    def tx(self, component: int) -> mavlink.MAVLink:
        mav = self._senders.get(component)
        if mav is None:
            mav = mavlink.MAVLink(_Sink(self), srcSystem=self.system_id, srcComponent=component)
            if self._signing_key is not None:
                self._sign(mav)
            self._senders[component] = mav
        return mav

    def enable_signing(self, key: bytes, link_id: int) -> None:
        """Sign what we send and drop unsigned or badly signed input (HEARTBEAT excepted)."""
        self._signing_key = key
        self._link_id = link_id
        for mav in self._senders.values():
            self._sign(mav)
        for client in self._clients:
            self._sign_rx(client.rx)

    def _sign(self, mav: mavlink.MAVLink) -> None:
        mav.signing.secret_key = self._signing_key
        mav.signing.link_id = self._link_id
        mav.signing.sign_outgoing = True
        # MAVLink signing timestamps count 10 us units since 2015-01-01.
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)

    def _sign_rx(self, rx: mavlink.MAVLink) -> None:
        self._sign(rx)
        rx.signing.sign_outgoing = False
        rx.signing.allow_unsigned_callback = lambda _mav, msg_id: (
            msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT
        )

    # --------------------------------------------------------------------- clients
    def _accept(self) -> None:
        while len(self._clients) < MAX_CLIENTS:
            try:
                sock, addr = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.counters.send_errors += 1
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            rx = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=1)
            rx.robust_parsing = True
            if self._signing_key is not None:
                self._sign_rx(rx)
            self._clients.append(_Client(sock, (addr[0], addr[1]), rx))
            self.accepted += 1

    def _drop(self, client: _Client, reason: str | None) -> None:
        """Close ``client``, counting ``reason`` (None: the SITL is shutting down)."""
        if client in self._clients:
            self._clients.remove(client)
        if reason is not None:
            self.counters.by_reason[reason] = self.counters.by_reason.get(reason, 0) + 1
        with contextlib.suppress(OSError):
            client.sock.close()

    def _flush(self, client: _Client) -> None:
        while client.pending:
            try:
                n = client.sock.send(client.pending)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(client, "client gone")
                return
            del client.pending[:n]

    # --------------------------------------------------------------------- I/O
    def send_raw(self, buf: bytes) -> None:
        if self.muted:
            return
        for client in list(self._clients):
            client.pending += buf
            self._flush(client)
            if len(client.pending) > MAX_PENDING:
                self.counters.send_errors += 1
                self._drop(client, "client not reading")

    def poll(self) -> list[mavlink.MAVLink_message]:
        """Accept new clients, read what every client sent (bounded), return the valid
        messages in order; send what is still queued."""
        self._accept()
        out: list[mavlink.MAVLink_message] = []
        for client in list(self._clients):
            for _ in range(MAX_READS_PER_POLL):
                try:
                    data = client.sock.recv(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:
                    gone = exc.errno in (errno.ECONNRESET, errno.EPIPE, errno.ETIMEDOUT)
                    self._drop(client, "client reset" if gone else "client error")
                    break
                if not data:
                    self._drop(client, "client closed")
                    break
                self.counters.datagrams += 1  # reads, for a stream
                if self.muted:
                    self.counters.by_reason["link cut"] = (
                        self.counters.by_reason.get("link cut", 0) + 1
                    )
                    continue
                out.extend(self.counters.parse(client.rx, data))
            if client in self._clients:
                self._flush(client)
        return out

    def close(self) -> None:
        for client in list(self._clients):
            self._drop(client, None)
        self._listen.close()
