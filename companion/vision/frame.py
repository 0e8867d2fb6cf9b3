"""Frames and the interface every frame source implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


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


class FrameSourceError(RuntimeError):
    """A frame source cannot open or has failed for good; the message names it and why."""


class FrameTimeoutError(TimeoutError):
    """No frame arrived within the source's timeout; the source stays usable."""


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
