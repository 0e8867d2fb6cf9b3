"""The frame feed: each frame from the source, through the vision pipeline, to the features.

:class:`FrameFeedMixin` holds the frames task of :class:`companion.daemon.Companion`: it reads
the frame source, counts frames dropped and rejected, waits briefly for the attitude of a
frame's capture time, runs the pipeline in the vision worker, updates the velocity aid, and
publishes the newest valid features (and their times) for the control loop's next tick. The
state it works on is the companion's, set in ``Companion.__init__`` and declared below.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

from companion.estimation.velocity_aid import VelocityAid
from companion.link.interface import VehicleLink
from companion.rotations import yaw_of
from companion.run_stats import Stats
from companion.vision.attitude import AttitudeLookupError
from companion.vision.frame import (
    Frame,
    FrameDecodeError,
    FrameSourceError,
    FrameTimeoutError,
    WireFrame,
)
from companion.vision.pipeline import FeatureResult, VisionPipeline
from companion.workers import DaemonExecutor

log = logging.getLogger("companion")
UNDECODABLE = "undecodable"  # frames-rejected key of a frame that was not a JPEG
ATTITUDE_WAIT_S = 0.05  # a frame waits this long (local s) for the attitude of its time


class FrameFeedMixin:
    """The frames task of :class:`companion.daemon.Companion`, which inherits it."""

    # Set in Companion.__init__.
    link: VehicleLink
    pipeline: VisionPipeline
    stats: Stats
    _vision_pool: DaemonExecutor
    _aid: VelocityAid
    _feature: FeatureResult | None
    _new_feature: bool
    _feature_event: asyncio.Event
    _last_frame_number: int | None
    _feature_marks: tuple[int | None, int | None]

    async def _frames(self, source: Any) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                frame = await anext(source)
            except FrameTimeoutError:
                continue  # no frame for a while: the supervisor sees the age grow
            except StopAsyncIteration:
                log.warning("frame source ended: no more frames")
                return
            except FrameSourceError as exc:
                log.error("frame source ended: %s", exc)
                return
            received_us = self.link.autopilot_time_us()
            st = self.stats
            st.frames += 1
            if self._last_frame_number is not None and frame.number > self._last_frame_number + 1:
                st.frames_dropped += frame.number - self._last_frame_number - 1
            self._last_frame_number = frame.number
            await self._attitude_at(frame.capture_time_us)
            try:
                result = await loop.run_in_executor(self._vision_pool, self._features, frame)
            except FrameDecodeError as exc:
                log.warning("%s", exc)
                st.rejected[UNDECODABLE] = st.rejected.get(UNDECODABLE, 0) + 1
                continue
            except FrameSourceError as exc:
                log.error("frame source ended: %s", exc)
                return
            if result.ok:
                st.frames_valid += 1
                self._aid_update(result)
                self._feature = result
                self._feature_marks = (received_us, self.link.autopilot_time_us())
                self._new_feature = True
                self._feature_event.set()
            else:
                key = str(result.reason)
                st.rejected[key] = st.rejected.get(key, 0) + 1

    async def _attitude_at(self, t_us: int) -> None:
        """Wait until the attitude telemetry reaches ``t_us``, while the autopilot's clock is
        less than ATTITUDE_WAIT_S past it (and as long in local time): a camera that delivers a
        frame before the autopilot's attitude of its capture time (a follower camera on the
        simulator's truth, about 5 % of PX4 SIH's frames) would otherwise have it rejected as
        newer than every attitude; an attitude stream that lags for good (MAVSDK's queues on a
        busy host) is not waited for."""
        wait_us = ATTITUDE_WAIT_S * 1e6
        end = time.monotonic() + ATTITUDE_WAIT_S
        while (att := self.link.state.attitude) is None or att.time_us < t_us:
            now = self.link.autopilot_time_us()
            if time.monotonic() >= end or now is None or now >= t_us + wait_us:
                return  # the pipeline decides: held briefly, or rejected as too new
            await asyncio.sleep(0.002)

    def _aid_update(self, feat: FeatureResult) -> None:
        """The frame's moments against the autopilot's velocity (:class:`VelocityAid`)."""
        assert feat.s is not None
        try:
            yaw = yaw_of(tuple(self.pipeline.history.at(feat.capture_time_us)))
        except AttitudeLookupError:
            return
        self._aid.update(feat.capture_time_us, feat.s, yaw, self.link.state.velocity_samples)

    def _features(self, frame: Frame | WireFrame) -> FeatureResult:
        """Decode (if the source did not) and process one frame: in the vision worker."""
        return self.pipeline.process(frame.decoded())
