"""Frames from the SITL's camera: the UDP protocol of docs/frame-protocol.md.

Datagrams are reassembled as they arrive (in the event loop: it is a dictionary update);
only the newest complete JPEG is kept, and it is decoded off the event loop when the
consumer asks for the next frame, so frames the controller has no time for are never
decoded.
"""

from __future__ import annotations

import asyncio
import logging
import socket

import cv2
import numpy as np

from companion.vision.camera import binning_of
from companion.vision.frame import Frame, FrameSourceError, FrameTimeoutError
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
    greyscale. Counters: ``received``, ``stale`` (complete frames replaced by a newer one
    before being read), ``undecodable``, and the reassembler's ``bad``/``dropped``.
    """

    def __init__(
        self,
        host: str,
        port: int,
        sensor_px: tuple[int, int],
        timeout_s: float = 1.0,
        color: bool = False,
    ) -> None:
        self.host, self.port = host, port
        self.sensor_px = sensor_px
        self.timeout_s = timeout_s
        self.color = color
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

    async def __anext__(self) -> Frame:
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
            image = await asyncio.to_thread(_decode, encoded.jpeg, self.color)
            if image is None:
                self.undecodable += 1
                log.warning(
                    "frame %d from %s is not a decodable JPEG", encoded.frame_number, self.name
                )
                continue
            try:
                binning = binning_of(image.shape, self.sensor_px)
            except ValueError as exc:
                msg = f"{self.name}: frame {encoded.frame_number}: {exc}"
                raise FrameSourceError(msg) from None
            return Frame(image, encoded.frame_number, encoded.capture_time_us, binning)


def _decode(jpeg: bytes, color: bool) -> np.ndarray | None:
    flags = cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), flags)
