"""Frames from the SITL's camera: the UDP protocol of docs/frame-protocol.md.

Datagrams are reassembled as they arrive (in the event loop: it is a dictionary update);
only the newest complete frame (a JPEG or raw rows) is kept, and it is decoded off the event
loop when the consumer asks for the next frame, so frames the controller has no time for are
never decoded. With ``decode=False`` the consumer gets the :class:`WireFrame` and decodes it
itself, in the thread that processes it (the daemon: one worker hop per frame, not two).
"""

from __future__ import annotations

import asyncio
import logging
import socket

from companion.vision.frame import (
    Frame,
    FrameDecodeError,
    FrameSourceError,
    FrameTimeoutError,
    WireFrame,
)
from companion.vision.frame_protocol import EncodedFrame, FrameReassembler

log = logging.getLogger(__name__)

RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024


class _Receiver(asyncio.DatagramProtocol):
    def __init__(self, source: SitlUdpFrameSource) -> None:
        self.source = source

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        self.source._on_datagram(data)

    def error_received(self, exc: Exception) -> None:
        log.warning("frame socket error: %s", exc)


class SitlUdpFrameSource:
    """Async iterator of :class:`Frame` received on ``udp://host:port``.

    ``port`` 0 binds any free port (``port`` holds the bound one after :meth:`open`).
    ``sensor_px`` (width, height) is the profile's full sensor, from which each frame's
    binning is inferred. ``timeout_s`` bounds each wait; ``color`` decodes BGR instead of
    greyscale; ``decode`` False yields :class:`WireFrame` (the consumer decodes). Counters:
    ``received``, ``stale`` (complete frames replaced by a newer one before being read),
    ``undecodable`` (decoded here), and the reassembler's ``bad``/``dropped``.
    """

    def __init__(
        self,
        host: str,
        port: int,
        sensor_px: tuple[int, int],
        timeout_s: float = 1.0,
        color: bool = False,
        decode: bool = True,
    ) -> None:
        self.host, self.port = host, port
        self.sensor_px = sensor_px
        self.timeout_s = timeout_s
        self.color = color
        self.decode = decode
        self.reassembler = FrameReassembler()
        self.received = 0
        self.stale = 0
        self.undecodable = 0
        self._latest: EncodedFrame | None = None
        self._event = asyncio.Event()
        self._transport: asyncio.DatagramTransport | None = None
        self._closed = False

    @property
    def name(self) -> str:
        return f"udp://{self.host}:{self.port}"

    async def open(self) -> None:
        """Bind the socket; raises :class:`FrameSourceError` naming the address and reason."""
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # One full-resolution frame is several 60 kB datagrams arriving back to back;
            # the default receive buffer (~200 kB) silently drops the tail of it.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            sock.bind((self.host, self.port))
            sock.setblocking(False)
            transport, _ = await loop.create_datagram_endpoint(lambda: _Receiver(self), sock=sock)
        except OSError as exc:
            sock.close()
            raise FrameSourceError(
                f"cannot listen for SITL frames on {self.name}: {exc.strerror or exc}"
            ) from exc
        granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if granted < RECEIVE_BUFFER_BYTES:
            log.warning(
                "%s: receive buffer is %d bytes (asked %d; raise net.core.rmem_max):"
                " large frames may be dropped",
                self.name,
                granted,
                RECEIVE_BUFFER_BYTES,
            )
        self._transport = transport  # type: ignore[assignment]
        self._closed = False
        self.port = int(transport.get_extra_info("sockname")[1])  # the real one if 0 was asked

    async def close(self) -> None:
        self._closed = True
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._event.set()  # wake a waiting consumer so that it ends

    async def __aenter__(self) -> SitlUdpFrameSource:
        await self.open()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    def __aiter__(self) -> SitlUdpFrameSource:
        return self

    def _on_datagram(self, data: bytes) -> None:
        frame = self.reassembler.feed(data)
        if frame is None:
            return
        self.received += 1
        if self._latest is not None:
            self.stale += 1
        self._latest = frame
        self._event.set()

    async def __anext__(self) -> Frame | WireFrame:
        if self._transport is None and not self._closed:
            raise FrameSourceError(f"{self.name}: open() the source before reading")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        while True:
            if self._closed:
                raise StopAsyncIteration
            if self._latest is None:
                self._event.clear()
                try:
                    await asyncio.wait_for(self._event.wait(), max(0.0, deadline - loop.time()))
                except TimeoutError:
                    raise FrameTimeoutError(
                        f"no frame on {self.name} for {self.timeout_s:.2f} s"
                    ) from None
                continue
            encoded, self._latest = self._latest, None
            frame = WireFrame(
                encoded.payload,
                encoded.frame_number,
                encoded.capture_time_us,
                self.sensor_px,
                self.color,
                encoded.raw_width,
                encoded.colour,
            )
            if not self.decode:
                return frame
            try:
                return await asyncio.to_thread(frame.decoded)
            except FrameDecodeError as exc:
                self.undecodable += 1
                log.warning("%s from %s", exc, self.name)
            except FrameSourceError as exc:
                raise FrameSourceError(f"{self.name}: {exc}") from None
