"""The link and camera of one profile, opened for the bench tools (``check``, ``teach``).

Nothing here commands the vehicle: the link only connects (HEARTBEAT, stream rates) and
listens; the camera's frames go through the same :class:`VisionPipeline` as in flight.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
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


MIN_SAMPLES = 2  # messages of a stream for a rate: one period between the first and the last


def autopilot_stamp_s(msg: Any) -> float | None:
    """The autopilot's own time of a message (s): its ``time_boot_ms`` or ``time_usec``; None
    when it carries neither (HEARTBEAT) or leaves it 0."""
    for name, scale in (("time_boot_ms", 1e-3), ("time_usec", 1e-6)):
        value = getattr(msg, name, None)
        if value:
            return float(value) * scale
    return None


class CountingLink(MavlinkLink):
    """A :class:`MavlinkLink` that also records each of the autopilot's messages by type
    (arrival, local s; its own stamp, s), so a bench check can report the rate of each
    stream."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.arrivals: dict[str, list[tuple[float, float | None]]] = {}

    def _dispatch(self, msg: Any, now: float, addr: Any) -> None:
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (
            self.cfg.target_system,
            self.cfg.target_component,
        ):
            self.arrivals.setdefault(msg.get_type(), []).append((now, autopilot_stamp_s(msg)))
        super()._dispatch(msg, now, addr)

    def mark(self) -> float:
        """Now (local s), for :meth:`rates_since`."""
        return time.monotonic()

    def rates_since(self, mark: float) -> dict[str, float | None]:
        """Messages per second of the AUTOPILOT's clock, by type, of those that arrived since
        ``mark``: (n - 1) over the time from the first to the last, which does not depend on
        where the window's edges fall (n over the window does: 0.5 Hz for a 1 Hz stream in
        2 s). The time is the messages' own stamps when each has a later one than the last,
        so that a busy host's late reads do not bunch them; else their arrival, scaled by
        the autopilot clock's rate (local seconds while it is unknown). None for a type
        seen fewer than MIN_SAMPLES times (too few samples for a rate)."""
        per_local_s = self.clock.rate if self.clock.rate_known else 1.0
        out: dict[str, float | None] = {}
        for name in sorted(self.arrivals):
            seen = [(t, stamp) for t, stamp in self.arrivals[name] if t >= mark]
            if not seen:
                continue
            stamps = [stamp for _, stamp in seen]
            if None not in stamps and all(b > a for a, b in itertools.pairwise(stamps)):
                span = stamps[-1] - stamps[0]  # type: ignore[operator]
            else:
                span = (seen[-1][0] - seen[0][0]) * per_local_s
            out[name] = (len(seen) - 1) / span if len(seen) >= MIN_SAMPLES and span > 0 else None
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
