"""Byte transports of the link on the asyncio loop: UDP datagrams, a serial port, a TCP stream.

None ever blocks: UDP uses ``loop.create_datagram_endpoint``; serial opens the device
non-blocking, puts it in raw mode with termios and reads it with ``loop.add_reader`` (no
pyserial). Serial baud rates are the POSIX/Linux ``termios.B<rate>`` constants (50 .. 4000000
on Linux); an unsupported rate raises :class:`LinkConfigError` when the link opens. TCP is a
client on asyncio streams that reconnects by itself (:class:`TcpTransport`).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import socket
import termios
from collections.abc import Callable
from typing import Any

from companion.link.errors import LinkConfigError
from companion.link.url import LinkUrl, SerialUrl, TcpUrl, UdpUrl

Address = tuple[str, int]
OnData = Callable[[bytes, Address | None], None]

log = logging.getLogger("companion.link")


class Transport:
    """Interface: ``open(on_data)``, ``send(data) -> bool``, ``close()``.

    ``datagram`` is True when every ``on_data`` call carries whole MAVLink frames (UDP), so the
    parser may restart at each call; False for a byte stream (serial).
    """

    datagram = False
    errors = 0

    async def open(self, on_data: OnData) -> None:
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        """Hand ``data`` to the OS; False if there is nowhere to send it yet."""
        raise NotImplementedError

    def set_peer(self, addr: Address | None) -> None:
        """Where replies go (``udpin``: the autopilot's address); ignored by other transports."""

    def close(self) -> None:
        raise NotImplementedError

    async def wait_closed(self) -> None:
        """Return once the OS resource is released (a UDP port can be bound again)."""


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.owner._received(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        # ECONNREFUSED after sending to a port nobody listens on: the autopilot may start later.
        self.owner.errors += 1

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._closed.set()


class UdpTransport(Transport):
    """``udpin``: bound to host:port, replies to the peer set by ``set_peer`` (the autopilot);
    ``udpout``: bound to an ephemeral port, sends to host:port."""

    datagram = True

    def __init__(self, url: UdpUrl) -> None:
        self.url = url
        self.peer: Address | None = None if url.listen else (url.host, url.port)
        self.local_address: Address | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._on_data: OnData | None = None
        self._closed = asyncio.Event()
        self.errors = 0

    async def open(self, on_data: OnData) -> None:
        loop = asyncio.get_running_loop()
        self._on_data = on_data
        local = (self.url.host, self.url.port) if self.url.listen else ("0.0.0.0", 0)
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Datagrams(self), local_addr=local
            )
        except OSError as exc:
            raise LinkConfigError(f"{self.url}: cannot bind {local[0]}:{local[1]}: {exc}") from None
        self._transport = transport
        sockname = transport.get_extra_info("sockname")
        self.local_address = (sockname[0], sockname[1])

    def _received(self, data: bytes, addr: Address) -> None:
        if self._on_data is not None:
            self._on_data(data, addr)

    def set_peer(self, addr: Address | None) -> None:
        if self.url.listen and addr is not None:
            self.peer = addr

    def send(self, data: bytes) -> bool:
        if self._transport is None or self._transport.is_closing() or self.peer is None:
            return False
        self._transport.sendto(data, self.peer)
        return True

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        else:
            self._closed.set()

    async def wait_closed(self) -> None:
        # asyncio closes the socket on the next loop iteration; bounded all the same.
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                await self._closed.wait()


def termios_baud(baud: int) -> int:
    """The termios speed constant for ``baud`` bits/s; LinkConfigError if the OS has none."""
    const = getattr(termios, f"B{baud}", None)
    if const is None:
        rates = sorted(int(n[1:]) for n in dir(termios) if n[:1] == "B" and n[1:].isdigit())
        raise LinkConfigError(f"baud rate {baud} not supported here (supported: {rates})")
    return const


class SerialTransport(Transport):
    """A serial device in raw 8N1 mode without flow control, read with ``add_reader``."""

    datagram = False

    def __init__(self, url: SerialUrl) -> None:
        self.url = url
        self._fd: int | None = None
        self._on_data: OnData | None = None
        self._pending = bytearray()
        self._writing = False
        self.errors = 0

    async def open(self, on_data: OnData) -> None:
        speed = termios_baud(self.url.baud)
        try:
            fd = os.open(self.url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise LinkConfigError(f"{self.url}: cannot open: {exc.strerror}") from None
        try:
            attrs = termios.tcgetattr(fd)
            # cfmakeraw: no echo, no line editing, no CR/LF translation, 8 data bits.
            attrs[0] &= ~(
                termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP
                | termios.INLCR | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF
            )  # fmt: skip
            attrs[1] &= ~termios.OPOST
            attrs[2] &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
            attrs[2] |= termios.CS8 | termios.CREAD | termios.CLOCAL
            attrs[3] &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG)
            attrs[3] &= ~termios.IEXTEN
            attrs[4] = attrs[5] = speed
            attrs[6][termios.VMIN] = 0
            attrs[6][termios.VTIME] = 0
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            os.close(fd)
            raise LinkConfigError(f"{self.url}: cannot configure the port: {exc}") from None
        self._fd = fd
        self._on_data = on_data
        asyncio.get_running_loop().add_reader(fd, self._readable)

    def _readable(self) -> None:
        if self._fd is None:
            return
        while True:
            try:
                data = os.read(self._fd, 4096)
            except BlockingIOError:
                return
            except OSError as exc:
                # EIO when the other end of a pty or a USB adapter goes away: stop reading.
                self.errors += 1
                if exc.errno == errno.EIO:
                    asyncio.get_running_loop().remove_reader(self._fd)
                return
            if not data:
                return
            if self._on_data is not None:
                self._on_data(data, None)

    def send(self, data: bytes) -> bool:
        if self._fd is None:
            return False
        if self._writing:
            self._pending += data
            return True
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError:
            self.errors += 1
            return False
        if n < len(data):
            self._pending += data[n:]
            self._writing = True
            asyncio.get_running_loop().add_writer(self._fd, self._writable)
        return True

    def _writable(self) -> None:
        if self._fd is None:
            return
        try:
            n = os.write(self._fd, self._pending)
        except BlockingIOError:
            return
        except OSError:
            self.errors += 1
            n = len(self._pending)  # the port is gone: drop what was queued
        del self._pending[:n]
        if not self._pending:
            self._writing = False
            asyncio.get_running_loop().remove_writer(self._fd)

    def close(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(RuntimeError):  # no running loop at interpreter exit
            loop = asyncio.get_running_loop()
            loop.remove_reader(fd)
            loop.remove_writer(fd)
        os.close(fd)


class TcpTransport(Transport):
    """A TCP client of ``url``, on asyncio streams, owning one task that connects and reads.

    Reconnect behaviour: ``open`` returns at once and the task connects in the background
    (each attempt bounded by ``connect_timeout_s``); when the connection fails, closes, errors
    or stays silent for ``idle_timeout_s`` (every read is bounded by it: an autopilot sends a
    HEARTBEAT at least every second), the socket is dropped and the task connects again after
    ``retry_s``, doubling up to ``retry_max_s``, until :meth:`close`. While there is no
    connection ``send`` returns False (the data is dropped: setpoints are re-sent anyway), and
    so it does when more than ``max_buffer`` bytes already wait in the socket's write buffer
    rather than queueing without bound behind a stalled peer. ``connections`` counts the
    connections made, ``last_error`` says why the last attempt or connection ended.
    """

    datagram = False

    def __init__(
        self,
        url: TcpUrl,
        connect_timeout_s: float = 2.0,
        idle_timeout_s: float = 5.0,
        retry_s: float = 0.2,
        retry_max_s: float = 2.0,
        max_buffer: int = 64 * 1024,
    ) -> None:
        self.url = url
        self.connect_timeout_s = connect_timeout_s
        self.idle_timeout_s = idle_timeout_s
        self.retry_s = retry_s
        self.retry_max_s = retry_max_s
        self.max_buffer = max_buffer
        self.connections = 0
        self.last_error: str | None = None
        self.errors = 0
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None
        self._on_data: OnData | None = None

    @property
    def connected(self) -> bool:
        return self._writer is not None and not self._writer.is_closing()

    async def open(self, on_data: OnData) -> None:
        if self._task is not None:
            return
        self._on_data = on_data
        self._task = asyncio.get_running_loop().create_task(
            self._run(), name=f"link.tcp {self.url.host}:{self.url.port}"
        )

    async def _run(self) -> None:
        delay = self.retry_s
        while True:
            try:
                async with asyncio.timeout(self.connect_timeout_s):
                    reader, writer = await asyncio.open_connection(self.url.host, self.url.port)
            except (OSError, TimeoutError) as exc:
                self._note(f"connect: {exc!r}")
                await asyncio.sleep(delay)
                delay = min(self.retry_max_s, delay * 2.0)
                continue
            sock = writer.get_extra_info("socket")
            if sock is not None:
                # Setpoints are small and late ones are worthless: no Nagle batching.
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._writer = writer
            self.connections += 1
            delay = self.retry_s
            log.info("tcp %s:%d connected", self.url.host, self.url.port)
            try:
                await self._read(reader)
            finally:
                self._writer = None
                writer.close()
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(1.0):
                        await writer.wait_closed()
            await asyncio.sleep(delay)

    async def _read(self, reader: asyncio.StreamReader) -> None:
        while True:
            try:
                async with asyncio.timeout(self.idle_timeout_s):
                    data = await reader.read(65536)
            except TimeoutError:
                self._note(f"nothing received for {self.idle_timeout_s:g} s")
                return
            except OSError as exc:
                self._note(f"read: {exc!r}")
                return
            if not data:
                self._note("closed by the peer")
                return
            if self._on_data is not None:
                self._on_data(data, None)

    def _note(self, why: str) -> None:
        if why != self.last_error:
            log.warning("tcp %s:%d: %s", self.url.host, self.url.port, why)
        self.last_error = why
        self.errors += 1

    def send(self, data: bytes) -> bool:
        writer = self._writer
        if writer is None or writer.is_closing():
            return False
        if writer.transport.get_write_buffer_size() > self.max_buffer:
            return False
        writer.write(data)
        return True

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    async def wait_closed(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            await asyncio.wait({task}, timeout=2.0)  # bounded; the task was cancelled


def make_transport(url: LinkUrl) -> Transport:
    """The transport for a parsed link URL."""
    if isinstance(url, UdpUrl):
        return UdpTransport(url)
    if isinstance(url, TcpUrl):
        return TcpTransport(url)
    return SerialTransport(url)
