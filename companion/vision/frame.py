"""Frames and the interface every frame source implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from companion.vision.camera import binning_of


@dataclass(frozen=True)
class Frame:
    """One camera frame.

    ``image`` is uint8 (rows, cols) greyscale or (rows, cols, 3) BGR; ``number`` increases by
    one per frame the camera produced (gaps are dropped frames); ``capture_time_us`` is the
    exposure time on the autopilot's clock (us since its boot); ``binning`` is the factor
    between the sensor's full resolution and this image.
    """

    image: np.ndarray
    number: int
    capture_time_us: int
    binning: int

    def decoded(self) -> Frame:
        """The frame itself (see :meth:`WireFrame.decoded`)."""
        return self


class FrameSourceError(RuntimeError):
    """A frame source cannot open or has failed for good; the message names it and why."""


class FrameTimeoutError(TimeoutError):
    """No frame arrived within the source's timeout; the source stays usable."""


class FrameDecodeError(ValueError):
    """A received frame is not a decodable image; the source stays usable."""


@dataclass(frozen=True)
class WireFrame:
    """A frame as it was received, not decoded yet: ``payload`` is a JPEG, or with
    ``raw_width`` > 0 the image's rows of ``raw_width`` pixels (3 bytes each, BGR, when
    ``raw_colour``, else 1). ``number`` and ``capture_time_us`` as in :class:`Frame`;
    ``sensor_px`` (width, height) the full sensor its binning is inferred from; ``color``
    decodes BGR instead of greyscale.

    :meth:`decoded` is CPU-bound for a JPEG (about 1 ms at 648x486): a consumer calls it in
    the worker thread that then processes the frame, so that decoding costs no thread hop of
    its own and the image is still in that core's cache when the detector reads it.
    """

    payload: bytes
    number: int
    capture_time_us: int
    sensor_px: tuple[int, int]
    color: bool = False
    raw_width: int = 0
    raw_colour: bool = False

    def decoded(self) -> Frame:
        """The decoded :class:`Frame`; raises :class:`FrameDecodeError` for bytes that are
        not a JPEG (or not whole rows) and :class:`FrameSourceError` for an image no binning
        of the sensor makes."""
        image = self._raw_image() if self.raw_width else self._jpeg_image()
        try:
            binning = binning_of(image.shape, self.sensor_px)
        except ValueError as exc:
            raise FrameSourceError(f"frame {self.number}: {exc}") from None
        return Frame(image, self.number, self.capture_time_us, binning)

    def _jpeg_image(self) -> np.ndarray:
        flags = cv2.IMREAD_COLOR if self.color else cv2.IMREAD_GRAYSCALE
        image = cv2.imdecode(np.frombuffer(self.payload, np.uint8), flags)
        if image is None:
            raise FrameDecodeError(f"frame {self.number} is not a decodable JPEG")
        return image

    def _raw_image(self) -> np.ndarray:
        channels = 3 if self.raw_colour else 1
        row = self.raw_width * channels
        if not self.payload or len(self.payload) % row:
            raise FrameDecodeError(
                f"raw frame {self.number}: {len(self.payload)} bytes are not whole rows of"
                f" {self.raw_width} px x {channels} channel(s)"
            )
        # A view of the received bytes (read-only; the pipeline never writes into a frame).
        flat = np.frombuffer(self.payload, np.uint8)
        shape = (len(self.payload) // row, self.raw_width) + ((3,) if self.raw_colour else ())
        image = flat.reshape(shape)
        if self.raw_colour != self.color:
            code = cv2.COLOR_GRAY2BGR if self.color else cv2.COLOR_BGR2GRAY
            image = cv2.cvtColor(image, code)
        return image


@runtime_checkable
class FrameSource(Protocol):
    """``async with source: async for frame in source: ...``.

    Iteration yields the newest frame (older undelivered ones are dropped), raises
    :class:`FrameTimeoutError` when none arrives within the timeout (iterate again to keep
    waiting) and ends (StopAsyncIteration) only when the source is exhausted or closed.
    """

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    def __aiter__(self) -> FrameSource: ...

    async def __anext__(self) -> Frame: ...
