"""Frames from ``cv2.VideoCapture``: a V4L2 device, a network stream or a video file.

Capture runs in a worker thread (``read()`` blocks for up to a frame period, or longer on a
stalled stream) and hands over only its newest frame: the controller wants the latest image,
never a queue of old ones. Frames carry no timestamp of the autopilot's clock. With
``timestamps="stream"`` each is stamped from its presentation timestamp (``CAP_PROP_POS_MSEC``
after ``read()``: the PTS of FFmpeg streams and files, the driver's buffer time of V4L2), mapped
onto the autopilot clock by :class:`~companion.vision.stream_clock.StreamClock`, with
``capture_latency_s`` the stream's minimum latency; a stream without usable PTS falls back,
with one warning, to what ``timestamps="arrival"`` does: ``clock_us()`` when ``read()``
returns, minus ``capture_latency_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Literal
from urllib.parse import urlparse

import cv2
import numpy as np

from companion.vision.camera import binning_of
from companion.vision.frame import Frame, FrameSourceError, FrameTimeoutError
from companion.vision.stream_clock import StreamClock

log = logging.getLogger(__name__)

_STREAM_SCHEMES = ("rtsp", "rtsps", "rtp", "udp", "tcp", "http", "https", "srt", "rtmp")


def describe_uri(uri: str) -> tuple[str, int | str]:
    """Kind (``device``, ``stream`` or ``file``) and the argument for ``cv2.VideoCapture``."""
    if uri.isdigit():
        return "device", int(uri)
    if uri.startswith("/dev/"):
        return "device", uri
    if urlparse(uri).scheme.lower() in _STREAM_SCHEMES:
        return "stream", uri
    return "file", uri


def why_not_open(uri: str) -> str:
    """Best guess at why OpenCV could not open ``uri`` (OpenCV itself says only False)."""
    kind, arg = describe_uri(uri)
    if kind == "device":
        path = f"/dev/video{arg}" if isinstance(arg, int) else arg
        if not os.path.exists(path):
            return f"no such device ({path} does not exist)"
        if not os.access(path, os.R_OK | os.W_OK):
            return f"permission denied on {path} (is the user in group 'video'?)"
        return f"{path} exists but could not be opened (busy, or not a capture device)"
    if kind == "file":
        if not os.path.exists(uri):
            return "no such file"
        if not os.access(uri, os.R_OK):
            return "permission denied"
        return "OpenCV/FFmpeg cannot decode it (unknown container or codec)"
    return (
        "OpenCV/FFmpeg could not open the stream (unreachable, no data before the timeout,"
        " or an unsupported format)"
    )


class VideoCaptureSource:
    """Async iterator of :class:`Frame` from ``cv2.VideoCapture(uri)``.

    ``uri``: a device index ("0") or path ("/dev/video0"), a stream URL (rtsp://, udp://,
    http://, ...) or a video file. ``clock_us`` returns the autopilot's clock (us) and is
    called from the capture thread, so it must be thread-safe. ``sensor_px`` is the
    profile's full sensor (each frame's binning is inferred from it). A file is replayed at
    its own frame rate when ``realtime`` (else as fast as it decodes, still newest-wins) and
    iteration ends at its end; a device or stream that stops delivering raises
    :class:`FrameSourceError`. ``timestamps``: ``stream`` (from the PTS, see the module) or
    ``arrival``; ``capture_latency_s`` (s) is the stream's minimum latency or, on arrival, its
    typical one.
    """

    def __init__(
        self,
        uri: str,
        clock_us: Callable[[], int],
        sensor_px: tuple[int, int],
        timeout_s: float = 1.0,
        capture_latency_s: float = 0.0,
        realtime: bool = True,
        color: bool = False,
        open_timeout_s: float = 10.0,
        timestamps: Literal["stream", "arrival"] = "stream",
    ) -> None:
        self.uri = uri
        self.kind, self._arg = describe_uri(uri)
        self.clock_us = clock_us
        self.sensor_px = sensor_px
        self.timeout_s = timeout_s
        self.latency_us = round(capture_latency_s * 1e6)
        self.realtime = realtime
        self.color = color
        self.open_timeout_s = open_timeout_s
        self.timestamps = timestamps
        self.stream_clock: StreamClock | None = None  # a new one per open()
        self.grabbed = 0
        self.stale = 0
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._ended: str | None = None  # None while running; "" at end of file; else an error
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._event: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def name(self) -> str:
        return f"video source '{self.uri}'"

    def _open_capture(self) -> cv2.VideoCapture:
        ms = int(self.open_timeout_s * 1000)
        if self.kind == "stream":
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
            cap = cv2.VideoCapture(self._arg, cv2.CAP_FFMPEG, params)
        else:
            cap = cv2.VideoCapture(self._arg)
        if not cap.isOpened():
            cap.release()
            raise FrameSourceError(f"cannot open {self.name}: {why_not_open(self.uri)}")
        return cap

    async def open(self) -> None:
        """Open the capture and start its thread; raises :class:`FrameSourceError`."""
        self._loop = asyncio.get_running_loop()
        self._event = asyncio.Event()
        try:
            cap = await asyncio.wait_for(
                asyncio.to_thread(self._open_capture), self.open_timeout_s + 1.0
            )
        except TimeoutError:
            raise FrameSourceError(
                f"cannot open {self.name}: no answer within {self.open_timeout_s:.0f} s"
            ) from None
        self._stop.clear()
        self._ended = None
        if self.timestamps == "stream":
            self.stream_clock = StreamClock(self.latency_us)
        self._thread = threading.Thread(
            target=self._run, args=(cap,), name=f"capture {self.uri}", daemon=True
        )
        self._thread.start()

    async def close(self) -> None:
        """Stop the capture thread and release the device."""
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, self.open_timeout_s + 1.0)
            if self._thread.is_alive():
                log.warning("%s: capture thread did not stop", self.name)
            self._thread = None
        if self._event is not None:
            self._event.set()

    async def __aenter__(self) -> VideoCaptureSource:
        await self.open()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    def __aiter__(self) -> VideoCaptureSource:
        return self

    def _notify(self) -> None:
        loop, event = self._loop, self._event
        if loop is None or event is None:
            return
        # RuntimeError: the loop has closed, nobody is waiting any more.
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(event.set)

    def _stamp(self, cap: cv2.VideoCapture, arrival_us: int) -> int:
        """Capture time (us, autopilot clock) of the frame ``read()`` just returned."""
        clock = self.stream_clock
        # An unknown autopilot clock (0 before telemetry) would teach the estimator a bogus
        # offset; such frames cannot be de-rotated anyway (no attitude yet).
        if clock is None or arrival_us <= 0:
            return arrival_us - self.latency_us
        pts_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
        pts_us = round(pts_ms * 1000) if math.isfinite(pts_ms) else None
        stamp = clock.stamp(pts_us, arrival_us)
        if stamp.note is not None:
            log.warning("%s: %s", self.name, stamp.note)
        return stamp.capture_us

    def _run(self, cap: cv2.VideoCapture) -> None:
        fps = cap.get(cv2.CAP_PROP_FPS)
        period = 1.0 / fps if self.kind == "file" and self.realtime and 0 < fps < 1000 else 0.0
        next_time = time.monotonic()
        try:
            while not self._stop.is_set():
                ok, image = cap.read()
                arrival = self.clock_us()
                if not ok or image is None:
                    self._ended = "" if self.kind == "file" else "read failed (stream ended?)"
                    break
                if not self.color and image.ndim == 3:
                    image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                self.grabbed += 1
                stamp = self._stamp(cap, arrival)
                frame = Frame(np.ascontiguousarray(image), self.grabbed, stamp, 0)
                with self._lock:
                    if self._latest is not None:
                        self.stale += 1
                    self._latest = frame
                self._notify()
                if period:
                    next_time += period
                    self._stop.wait(max(0.0, next_time - time.monotonic()))
        except Exception as exc:  # the thread must report, not die silently
            self._ended = f"capture failed: {exc}"
        finally:
            cap.release()
            if self._ended is None:
                self._ended = "closed"
            self._notify()

    async def __anext__(self) -> Frame:
        if self._event is None or self._loop is None:
            raise FrameSourceError(f"{self.name}: open() the source before reading")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        while True:
            with self._lock:
                frame, self._latest = self._latest, None
            if frame is not None:
                try:
                    binning = binning_of(frame.image.shape, self.sensor_px)
                except ValueError as exc:
                    raise FrameSourceError(f"{self.name}: {exc}") from None
                return Frame(frame.image, frame.number, frame.capture_time_us, binning)
            if self._stop.is_set() or self._ended in ("", "closed"):
                raise StopAsyncIteration
            if self._ended:
                raise FrameSourceError(f"{self.name}: {self._ended}")
            self._event.clear()
            # Re-check after clear(): a frame may have landed between the check and clear().
            with self._lock:
                pending = self._latest is not None
            if pending or self._ended is not None:
                continue
            try:
                await asyncio.wait_for(self._event.wait(), max(0.0, deadline - loop.time()))
            except TimeoutError:
                msg = f"no frame from {self.name} for {self.timeout_s:.2f} s"
                raise FrameTimeoutError(msg) from None
