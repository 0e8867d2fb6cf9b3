"""Frames leave the SITL: JPEG or raw frames over UDP (docs/frame-protocol.md) and MPEG-TS
over UDP.

:class:`FrameStreamer` owns the UDP socket of the frame stream and works in simulation time:
``submit`` encodes a captured frame (or drops it, seeded) and queues it until its capture time
plus ``latency_s``; ``poll(t_now)`` sends what is due. It never blocks and never raises on a
send failure (nobody listening, full buffer): the frame counts as dropped, the sim goes on.

:class:`MpegTsStreamer` feeds OpenCV's FFmpeg writer (mp4v in MPEG-TS over UDP), the path a
companion using ``cv2.VideoCapture(url)`` on real hardware takes.
"""

from __future__ import annotations

import collections
import logging
import math
import socket
import urllib.parse

import cv2
import numpy as np

from sitl.camera.pinhole import image_size
from sitl.camera.protocol import encode_frame_datagrams
from sitl.camera.render import RenderedFrame
from sitl.config import CameraConfig

__all__ = ["FrameStreamer", "MpegTsStreamer", "encode_frame_datagrams", "encode_jpeg"]

log = logging.getLogger(__name__)

# Enough kernel buffer for a few full-resolution noisy frames (~0.5 MB each).
SEND_BUFFER_BYTES = 4 * 1024 * 1024


def _channels(image: np.ndarray, colour: bool) -> np.ndarray:
    """The (H, W) grey render as sent: itself, or in 3 BGR channels for a colour stream."""
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if colour and image.ndim == 2 else image


def encode_jpeg(image: np.ndarray, quality: int, colour: bool = False) -> bytes:
    """JPEG bytes of a (H, W) uint8 image; ``colour`` sends it as a 3-channel BGR JPEG."""
    ok, buf = cv2.imencode(
        ".jpg", _channels(image, colour), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _frame_payload(image: np.ndarray, cam: CameraConfig) -> tuple[bytes, int]:
    """The wire payload of a (H, W) uint8 image in ``cam.encoding`` and the raw width (px)
    its header carries: a JPEG and 0, or the rows themselves and the image's width."""
    if cam.encoding == "raw":
        rows = np.ascontiguousarray(_channels(image, cam.colour))
        return rows.tobytes(), rows.shape[1]
    return encode_jpeg(image, cam.jpeg_quality, cam.colour), 0


class FrameStreamer:
    """Owns the UDP socket; applies capture latency and seeded frame drops in SIM time.

    Frames go to ``cam.frame_host : cam.frame_port + port_offset``. Every submitted frame gets
    the next frame number, dropped or not, so a receiver sees drops as gaps.
    """

    def __init__(self, cam: CameraConfig, port_offset: int = 0) -> None:
        self._cam = cam
        port = cam.frame_port + port_offset
        if not 0 < port < 65536:
            raise ValueError(f"frame port {cam.frame_port} + offset {port_offset} is not a port")
        # Resolved once: sendto with a host name would resolve it for every datagram.
        self.destination = (socket.gethostbyname(cam.frame_host), port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        self._rng = np.random.default_rng(cam.seed + 2)
        self._queue: collections.deque[tuple[float, list[bytes]]] = collections.deque()
        self._next_number = 0
        self.frames_sent = 0
        self.frames_dropped = 0

    @property
    def next_frame_number(self) -> int:
        """Frame number the next submitted frame gets."""
        return self._next_number

    def submit(self, t_capture: float, frame: RenderedFrame) -> None:
        """Encode the frame captured at sim time ``t_capture`` (s) and queue it for sending.

        The capture timestamp is ``t_capture`` in us on the autopilot's clock; the latency only
        delays the send. A frame may be dropped here with ``cam.drop_probability``.
        """
        number = self._next_number
        self._next_number += 1
        if self._cam.drop_probability > 0 and self._rng.random() < self._cam.drop_probability:
            self.frames_dropped += 1
            return
        capture_us = round(t_capture * 1e6)
        payload, width = _frame_payload(frame.image, self._cam)
        datagrams = encode_frame_datagrams(
            number, capture_us, payload, self._cam.colour, raw_width=width
        )
        self._queue.append((t_capture + self._cam.latency_s, datagrams))

    def poll(self, t_now: float) -> int:
        """Send every queued frame due by sim time ``t_now`` (s); return how many were sent."""
        sent = 0
        while self._queue and self._queue[0][0] <= t_now:
            _, datagrams = self._queue.popleft()
            try:
                for datagram in datagrams:
                    self._sock.sendto(datagram, self.destination)
            except OSError as exc:  # nobody listening, buffer full: the frame is lost
                log.debug("frame not sent to %s: %s", self.destination, exc)
                self.frames_dropped += 1
                continue
            sent += 1
        self.frames_sent += sent
        return sent

    @property
    def pending(self) -> int:
        """Frames encoded and waiting for their send time."""
        return len(self._queue)

    def close(self) -> None:
        """Close the socket; queued frames are discarded."""
        self._queue.clear()
        self._sock.close()


def writer_url(url: str) -> str:
    """The URL for OpenCV's FFmpeg writer: add ``pkt_size=1316`` and the ``.ts`` format hint.

    FFmpeg picks the container from the name's extension; a bare ``udp://host:port`` has none,
    so ``fmt=.ts`` (ignored by the UDP protocol) ends the URL; 1316 = 7 TS packets of 188 bytes
    keeps each datagram under a typical MTU.
    """
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "udp" or url.endswith(".ts"):
        return url
    query = urllib.parse.parse_qsl(parts.query)
    keys = {k for k, _ in query}
    if "pkt_size" not in keys:
        query.append(("pkt_size", "1316"))
    query = [(k, v) for k, v in query if k != "fmt"] + [("fmt", ".ts")]
    return urllib.parse.urlunsplit(parts._replace(query=urllib.parse.urlencode(query)))


def with_port_offset(url: str, port_offset: int) -> str:
    """``url`` with ``port_offset`` added to its port (``--instance N``)."""
    if port_offset == 0:
        return url
    parts = urllib.parse.urlsplit(url)
    if parts.port is None:
        raise ValueError(f"{url} has no port to offset")
    netloc = f"{parts.hostname}:{parts.port + port_offset}"
    return urllib.parse.urlunsplit(parts._replace(netloc=netloc))


class MpegTsStreamer:
    """MPEG-TS (mp4v) over UDP through ``cv2.VideoWriter(url, cv2.CAP_FFMPEG, ...)``.

    ``url``: e.g. ``udp://127.0.0.1:5700`` (see :func:`writer_url`); ``fps``: nominal frame
    rate (Hz); ``size``: (width, height) px. Frames are greyscale unless ``is_color``.
    """

    def __init__(self, url: str, fps: float, size: tuple[int, int], is_color: bool = False) -> None:
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be > 0, got {fps}")
        self.url = writer_url(url)
        self.size = (int(size[0]), int(size[1]))
        self._is_color = is_color
        fourcc = cv2.VideoWriter_fourcc(*"mp4v")
        self._writer = cv2.VideoWriter(self.url, cv2.CAP_FFMPEG, fourcc, fps, self.size, is_color)
        if not self._writer.isOpened():
            raise RuntimeError(
                f"cannot open an MPEG-TS writer on {self.url!r} (OpenCV needs its FFmpeg backend"
                " with the mp4v encoder and the udp protocol)"
            )
        self.frames_written = 0

    @classmethod
    def from_config(cls, cam: CameraConfig, port_offset: int = 0) -> MpegTsStreamer | None:
        """The streamer of ``cam.mpegts_url`` (port offset applied), or None when it is off."""
        if cam.mpegts_url is None:
            return None
        url = with_port_offset(cam.mpegts_url, port_offset)
        return cls(url, cam.frame_rate_hz, image_size(cam), is_color=cam.colour)

    def write(self, image: np.ndarray) -> None:
        """Encode and send one (H, W) uint8 frame (3-channel BGR when ``is_color``)."""
        height, width = image.shape[:2]
        if (width, height) != self.size:
            raise ValueError(
                f"frame is {width}x{height}, the stream is {self.size[0]}x{self.size[1]}"
            )
        if self._is_color and image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        elif not self._is_color and image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        self._writer.write(image)
        self.frames_written += 1

    def close(self) -> None:
        """Flush and close the writer."""
        self._writer.release()
