"""The camera of another simulator: follow its truth, render and stream frames, log the truth.

:class:`CameraFollower` is the I/O shell (one ``select`` loop, no threads). Everything runs on
the autopilot's clock as the truth messages carry it, never on the local clock: a frame is due
at ``k / frame_rate_hz`` of autopilot time (:class:`~sitl.camera.clock.FrameClock`, the SITL
camera's schedule); it is rendered once a truth sample at or past that time has arrived, from
the truth interpolated to it (:func:`~sitl.follow.truth.pose_at`), and stamped with it. So a
frame is late by at most one truth period (plus the render) and never made from stale truth:
when the truth stops, the frames stop; a frame time inside a gap of more than ``max_gap_s``
is skipped. The streamers are the SITL's own (:class:`~sitl.camera.stream.FrameStreamer`, with
``latency_s`` and ``drop_probability`` applied on the autopilot's clock, and
:class:`~sitl.camera.stream.MpegTsStreamer`), and the truth log is the SITL's format
(:mod:`sitl.truthlog`), one row per truth sample.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl.autopilot.quat import euler_of
from sitl.camera.clock import FrameClock
from sitl.camera.pinhole import inside_image, min_edge_px, project_points
from sitl.camera.render import CameraRenderer
from sitl.camera.stream import FrameStreamer, MpegTsStreamer
from sitl.config import SitlConfig
from sitl.follow.link import FollowLink, LinkUrl
from sitl.follow.source import SourceName, StatusTracker, TruthSource, VehicleStatus
from sitl.follow.truth import SAME_TIME_S, Geodetic, GeoTruth, TruthSample, pose_at, to_local
from sitl.truthlog import TruthLog

log = logging.getLogger("sitl.camera")

# Our identity on the followed links: not 255 (a GCS: ArduPilot's SYSID_MYGCS), a camera.
SYSTEM_ID = 247
COMPONENT_ID = 100  # MAV_COMP_ID_CAMERA
POLL_S = 0.05  # longest select(): how soon a stop or a lost truth is noticed (local s)
HISTORY = 32  # truth samples kept for interpolation
RESTART_S = 1.0  # the autopilot clock going back more than this: the autopilot restarted
NAN = float("nan")


@dataclass(frozen=True)
class FollowOptions:
    """How to follow. Link URLs carry the instance offset already; ``instance`` shifts the frame
    (and MPEG-TS) ports as ``sitl --instance`` does. ``target_ned``: (north, east) m of the
    target's profile points in the local frame. Times: ``sample_rate_hz`` Hz and ``max_gap_s``
    s of the autopilot's clock; ``truth_timeout_s`` local (wall) s."""

    source: SourceName
    follow: LinkUrl
    status: LinkUrl | None = None
    instance: int = 0
    origin: Geodetic | None = None
    target_ned: tuple[float, float] = (0.0, 0.0)
    truth_log: Path | None = None
    sample_rate_hz: float = 50.0
    truth_timeout_s: float = 1.0
    max_gap_s: float = 0.25


def percentiles(values: list[float]) -> dict[str, float | int]:
    """{n, p50, p95, p99, max} of ``values`` (rounded to 3 decimals); {n: 0} when empty."""
    if not values:
        return {"n": 0}
    a = np.asarray(values)
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"n": len(values), "p50": round(float(p50), 3), "p95": round(float(p95), 3),
            "p99": round(float(p99), 3), "max": round(float(a.max()), 3)}  # fmt: skip


class CameraFollower:
    """Follows one vehicle's truth on ``opts.follow`` (and its status on ``opts.status``).

    ``emit(event)`` receives the JSON events (``origin``, ``status``); ``run()`` loops until
    ``stop()``.
    """

    def __init__(
        self, cfg: SitlConfig, opts: FollowOptions, emit: Callable[[dict[str, Any]], None]
    ) -> None:
        self.cfg = cfg
        self.opts = opts
        self._emit = emit
        north, east = opts.target_ned
        target = dataclasses.replace(
            cfg.target, points_m=tuple((x + north, y + east, z) for x, y, z in cfg.target.points_m)
        )
        self.target_points = np.array(target.points_m, dtype=float)
        self.source = TruthSource(opts.source, opts.sample_rate_hz, SYSTEM_ID)
        self.status = StatusTracker()
        self.origin = opts.origin
        self.clock = FrameClock(cfg.camera.frame_rate_hz)
        self._history: collections.deque[tuple[TruthSample, float]] = collections.deque(
            maxlen=HISTORY
        )
        self._pending: list[TruthSample] = []
        self._frames: collections.deque[tuple[float, int]] = collections.deque(maxlen=8)
        self._stop = False
        self._started = time.monotonic()
        self._cpu0 = time.process_time()
        self._last_truth_rx: float | None = None
        self._lost = False
        self._waiting_warned = False
        self._reported_status = VehicleStatus()
        self.samples = 0
        self.stale_samples = 0  # not newer than the newest: duplicates, reordered datagrams
        self.restarts = 0
        self.truth_lost = 0
        self.frames_skipped = 0
        self.render_ms: list[float] = []
        self.send_ms: list[float] = []
        self.capture_to_sample_ms: list[float] = []
        self.sample_to_frame_ms: list[float] = []
        self._first_t: float | None = None
        self._last_t: float | None = None
        self.links: list[FollowLink] = []
        self.streamer: FrameStreamer | None = None
        self.mpegts: MpegTsStreamer | None = None
        self.truth: TruthLog | None = None
        try:
            self.follow = FollowLink("follow", opts.follow, SYSTEM_ID, COMPONENT_ID)
            self.links.append(self.follow)
            if opts.status is not None:
                self.links.append(FollowLink("status", opts.status, SYSTEM_ID, COMPONENT_ID))
            self.renderer = CameraRenderer(cfg.camera, target)
            self.streamer = FrameStreamer(cfg.camera, opts.instance)
            self.mpegts = MpegTsStreamer.from_config(cfg.camera, opts.instance)
            # One row per truth sample: due() is not used, so the rate is irrelevant.
            self.truth = TruthLog(opts.truth_log, math.inf) if opts.truth_log else None
        except Exception:
            self.close()
            raise

    def stop(self) -> None:
        self._stop = True

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        """Read, render, stream and log until ``stop()``; every wait is bounded by POLL_S."""
        fds = {link.fileno(): link for link in self.links}
        while not self._stop:
            ready, _, _ = select.select(list(fds), [], [], POLL_S)
            now = time.monotonic()
            for fd in ready:
                link = fds[fd]
                for msg in link.poll():
                    self._handle(link, msg, now)
            self.update(now)

    def _handle(self, link: FollowLink, msg: Any, now: float) -> None:
        self.status.feed(msg)
        if link is self.follow:
            try:
                geo = self.source.feed(msg, now)
            except ValueError as exc:  # a zero quaternion: counted, never fatal
                log.debug("bad truth message: %s", exc)
                self.follow.stats.bad_data += 1
                return
            if geo is not None:
                self.accept(geo, now)

    def accept(self, geo: GeoTruth, now: float) -> None:
        """Take one truth sample received at local time ``now`` (s)."""
        if self.origin is None:
            self.origin = geo.where
            self._emit({"event": "origin", "t_s": round(geo.t_s, 6),
                        "lat_deg": geo.where.lat_deg, "lon_deg": geo.where.lon_deg,
                        "alt_m": geo.where.alt_m})  # fmt: skip
        sample = to_local(geo, self.origin)
        if self._history:
            newest = self._history[-1][0]
            if sample.t_s < newest.t_s - RESTART_S:
                log.warning(
                    "autopilot clock went back from %.3f to %.3f s (a restart?): following anew",
                    newest.t_s,
                    sample.t_s,
                )
                self.restarts += 1
                self._history.clear()
                self._frames.clear()
                self.clock = FrameClock(self.cfg.camera.frame_rate_hz)
            elif sample.t_s <= newest.t_s + SAME_TIME_S:
                self.stale_samples += 1
                return
        if self._lost:
            log.info("truth resumed after %.2f s", now - (self._last_truth_rx or now))
            self._lost = False
        self._history.append((sample, now))
        self._pending.append(sample)
        self._last_truth_rx = now
        self.samples += 1
        if self._first_t is None:
            self._first_t = sample.t_s
        self._last_t = sample.t_s

    def update(self, now: float) -> None:
        """After reading: render the frame due by the newest truth, log the new samples, watch
        for lost truth, and send what the source must ask for."""
        if self._pending:
            newest = self._history[-1][0]
            t_frame = self.clock.due(newest.t_s)
            if t_frame is not None:
                self._capture(t_frame)
            assert self.streamer is not None
            self.streamer.poll(newest.t_s)
            for sample in self._pending:
                self._report_status(sample.t_s)
                self._log_truth(sample)
            self._pending.clear()
        timeout = self.opts.truth_timeout_s
        if self._last_truth_rx is None:
            if not self._waiting_warned and now - self._started > timeout:
                log.warning("no %s on %s yet: waiting", self.source.truth_type, self.opts.follow)
                self._waiting_warned = True
        elif not self._lost and now - self._last_truth_rx > timeout:
            self._lost = True
            self.truth_lost += 1
            log.warning(
                "no truth for %.1f s on %s: frames stopped until it resumes",
                timeout,
                self.opts.follow,
            )
        if self.follow.peer is not None and self.source.requests(self.follow.mav, now):
            self.follow.flush()

    def _capture(self, t_frame: float) -> None:
        assert self.streamer is not None
        samples = [s for s, _ in self._history]
        pose = pose_at(samples, t_frame, self.opts.max_gap_s)
        if pose is None:
            self.frames_skipped += 1
            log.debug("no truth around %.3f s: frame skipped", t_frame)
            return
        # The sample that made the frame renderable: the first at or past its time.
        trigger, trigger_rx = next(
            (s, rx) for s, rx in self._history if s.t_s >= t_frame - SAME_TIME_S
        )
        t0 = time.perf_counter()
        frame = self.renderer.render(t_frame, pose.position_ned, pose.q)
        t1 = time.perf_counter()
        self.streamer.submit(t_frame, frame)
        if self.mpegts is not None:
            self.mpegts.write(frame.image)
        self.streamer.poll(samples[-1].t_s)
        t2 = time.perf_counter()
        self._frames.append((t_frame, self.streamer.next_frame_number - 1))
        self.render_ms.append((t1 - t0) * 1e3)
        self.send_ms.append((t2 - t1) * 1e3)
        self.capture_to_sample_ms.append((trigger.t_s - t_frame) * 1e3)
        self.sample_to_frame_ms.append((time.monotonic() - trigger_rx) * 1e3)

    def _frame_number_at(self, t: float) -> int:
        for t_frame, number in reversed(self._frames):
            if t_frame <= t + SAME_TIME_S:
                return number
        return -1

    def _report_status(self, t_s: float) -> None:
        """Emit a ``status`` event when the followed vehicle's armed / mode / landed state
        changes, so an operator (or a test) knows what the truth rows from ``t_s`` on carry."""
        st = self.status.status(self.source.system_id)
        if st != self._reported_status:
            self._reported_status = dataclasses.replace(st)
            self._emit({"event": "status", "t_s": round(t_s, 6), **dataclasses.asdict(st)})

    def _log_truth(self, s: TruthSample) -> None:
        if self.truth is None:
            return
        cam = self.cfg.camera
        px, depth = project_points(self.target_points, s.position_ned, s.q, cam)
        st = self.status.status(self.source.system_id)
        self.truth.write(
            s.t_s,
            (
                s.t_s,
                *s.position_ned,
                *s.velocity_ned,
                *s.q,
                *euler_of(s.q),
                *s.rates_frd,
                NAN,  # the disturbance is the other simulator's secret
                NAN,
                NAN,
                st.armed,
                st.custom_mode,
                st.landed_state,
                int(self.renderer.is_hidden(s.t_s)),
                int(inside_image(px, depth, cam).all()),
                min_edge_px(px, depth, cam),
                self._frame_number_at(s.t_s),
            ),
        )

    # ------------------------------------------------------------------ reporting
    def summary(self) -> dict[str, Any]:
        """The ``stopped`` event: counts and the follower's own lag and cost per frame."""
        assert self.streamer is not None
        span = (self._last_t or 0.0) - (self._first_t or 0.0)
        return {
            "event": "stopped",
            "source": self.opts.source,
            "samples": self.samples,
            "sample_rate_hz": round((self.samples - 1) / span, 2) if span > 0 else None,
            "stale_samples": self.stale_samples,
            "unstamped_samples": self.source.unstamped,
            "other_vehicles": self.source.other_vehicles,
            "requests_sent": self.source.requests_sent,
            "restarts": self.restarts,
            "truth_lost": self.truth_lost,
            "frames_rendered": len(self.render_ms),
            "frames_sent": self.streamer.frames_sent,
            "frames_dropped": self.streamer.frames_dropped,
            "frames_skipped": self.frames_skipped,
            "mpegts_frames": self.mpegts.frames_written if self.mpegts is not None else None,
            "render_ms": percentiles(self.render_ms),
            "send_ms": percentiles(self.send_ms),
            # Autopilot ms from a frame's capture time to the truth sample that completed it.
            "capture_to_sample_ms": percentiles(self.capture_to_sample_ms),
            # Local ms from that sample's arrival to the frame handed to the socket.
            "sample_to_frame_ms": percentiles(self.sample_to_frame_ms),
            "links": {link.name: dataclasses.asdict(link.stats) for link in self.links},
            # The whole process since start: parsing, rendering, streaming, logging.
            "cpu_s": round(time.process_time() - self._cpu0, 3),
            "wall_s": round(time.monotonic() - self._started, 3),
        }

    def close(self) -> None:
        for part in (self.streamer, self.mpegts, self.truth, *self.links):
            if part is not None:
                part.close()
