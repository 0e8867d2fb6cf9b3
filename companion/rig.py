"""The link and camera of one profile, opened for the bench tools (``check``, ``teach``).

Nothing here commands the vehicle: the link only connects (HEARTBEAT, stream rates) and
listens; the camera's frames go through the same :class:`VisionPipeline` as in flight.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from companion.link.mavlink_link import MavlinkLink
from companion.vision.config import VisionConfig
from companion.vision.frame import FrameSourceError, FrameTimeoutError
from companion.vision.pipeline import FeatureResult, VisionPipeline


def vision_for_instance(vision: VisionConfig, n: int) -> VisionConfig:
    """The vision section for ``--instance N``: the SITL's frame port (or a ``udp://`` video
    URL's port) + N, as ``companion run`` does."""
    src = vision.source
    if n and src.kind == "sitl_udp":
        return dataclasses.replace(vision, source=dataclasses.replace(src, port=src.port + n))
    if n and src.uri is not None and src.uri.startswith("udp://"):
        head, sep, query = src.uri.partition("?")
        base, _, port = head.rpartition(":")
        if port.isdigit():
            uri = f"{base}:{int(port) + n}{sep}{query}"
            return dataclasses.replace(vision, source=dataclasses.replace(src, uri=uri))
    return vision


MIN_SAMPLES = 2  # arrivals of a stream for a rate: one period between the first and the last


class CountingLink(MavlinkLink):
    """A :class:`MavlinkLink` that also records when each of the autopilot's messages
    arrived, by type, so a bench check can report the rate of each stream."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.arrivals: dict[str, list[float]] = {}  # local s

    def _dispatch(self, msg: Any, now: float, addr: Any) -> None:
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (
            self.cfg.target_system,
            self.cfg.target_component,
        ):
            self.arrivals.setdefault(msg.get_type(), []).append(now)
        super()._dispatch(msg, now, addr)

    def mark(self) -> float:
        """Now (local s), for :meth:`rates_since`."""
        return time.monotonic()

    def rates_since(self, mark: float) -> dict[str, float | None]:
        """Messages per second of the AUTOPILOT's clock (local seconds when its rate is
        unknown), by type, of the messages that arrived since ``mark``: (n - 1) over the time
        from the first arrival to the last, which does not depend on where the window's edges
        fall (n over the window does: 0.5 Hz for a 1 Hz stream in 2 s). None for a type that
        arrived fewer than MIN_SAMPLES times (too few samples for a rate)."""
        per_local_s = self.clock.rate if self.clock.rate_known else 1.0
        out: dict[str, float | None] = {}
        for name in sorted(self.arrivals):
            t = [s for s in self.arrivals[name] if s >= mark]
            if not t:
                continue
            span = (t[-1] - t[0]) * per_local_s
            out[name] = (len(t) - 1) / span if len(t) >= MIN_SAMPLES and span > 0 else None
        return out


@dataclass
class FrameCollection:
    """What a camera delivered: ``frames`` received, the image ``shape`` and ``binning`` of
    the last, capture times (us, autopilot clock), the valid feature results, the count of
    each rejection reason and the last rejected result; ``wall_s`` the local time spent."""

    frames: int = 0
    shape: tuple[int, ...] | None = None
    binning: int | None = None
    capture_us: list[int] = field(default_factory=list)
    results: list[FeatureResult] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)
    last_rejected: FeatureResult | None = None
    timeouts: int = 0
    wall_s: float = 0.0

    @property
    def frame_rate_hz(self) -> float | None:
        """Frames per second of the autopilot's clock, from the capture times."""
        if len(self.capture_us) < 2 or self.capture_us[-1] <= self.capture_us[0]:
            return None
        return (len(self.capture_us) - 1) / ((self.capture_us[-1] - self.capture_us[0]) / 1e6)


async def collect_features(
    source: Any,
    pipeline: VisionPipeline,
    want_valid: int,
    timeout_s: float,
    min_wall_s: float = 0.0,
) -> FrameCollection:
    """Read frames from an open ``source`` through ``pipeline`` until ``want_valid`` of them
    gave features (and ``min_wall_s`` has passed), or ``timeout_s`` (local s) is over.

    The vision work runs in a worker thread; a source that ends stops the collection.
    """
    out = FrameCollection()
    start = time.monotonic()

    async def run() -> None:
        while len(out.results) < want_valid or time.monotonic() - start < min_wall_s:
            try:
                frame = await anext(source)
            except FrameTimeoutError:
                out.timeouts += 1
                continue
            except (FrameSourceError, StopAsyncIteration):
                return
            out.frames += 1
            out.shape = tuple(frame.image.shape)
            out.binning = frame.binning
            out.capture_us.append(frame.capture_time_us)
            result = await asyncio.to_thread(pipeline.process, frame)
            if result.ok:
                out.results.append(result)
            else:
                out.rejected[str(result.reason)] += 1
                out.last_rejected = result

    try:
        async with asyncio.timeout(timeout_s):
            await run()
    except TimeoutError:
        pass
    out.wall_s = time.monotonic() - start
    return out
