"""Capture times of stream frames from their presentation timestamps (PTS).

A frame arrives (autopilot clock) at its capture time plus the stream's latency, and the
latency's jitter (encoder, muxer, network, decoder, a busy capture thread) only ever adds
delay. Its PTS is its capture time on the camera's own clock, which differs from the autopilot
clock by an offset that drifts slowly. So ``arrival - pts = offset + latency``, and the
smallest ``arrival - pts`` over a sliding window is ``offset + min_latency`` (the frame that
took the fastest path): ``capture = pts + min(arrival - pts) - min_latency``. The estimate's
error is that of ``min_latency`` (a calibration) plus how far the window's fastest frame was
above the floor, never the jitter of the frame being stamped.

The window, :data:`WINDOW_US` = 20 s, trades two errors. With a drift of r between the two
clocks, a minimum up to W old is off by at most r W when the delay grows (camera clock slow);
consumer crystals drift <= 100 ppm, so 2 ms at 20 s. A shorter window risks holding no frame
near the floor: 20 s is 200 frames at 10 Hz, and a congested spell of a few seconds (a busy
radio, a loaded CPU) does not lift the floor it learnt before. The SITL at ``--speed K`` needs
no change: PTS and arrival are both simulation time.

A PTS that goes back, or that steps by more than :data:`JUMP_US` more or less than the
arrival clock, means the stream (or the autopilot clock) restarted: the window is emptied and
learnt again, and the step is reported. A frame repeating the last PTS, or without one, is
stamped ``arrival - min_latency``. A stream without usable PTS (none or stuck, often at 0, for
:data:`PROBE_FRAMES` frames in a row, or restarting over and over) is given up on: from then
on every frame is stamped ``arrival - min_latency``, reported once.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

WINDOW_US = 20_000_000
# A step of the PTS this far from that of the arrival clock is no network delay a servo could
# use (its frames would be seconds old): it is a new stream clock (or a new autopilot clock).
JUMP_US = 2_000_000
PROBE_FRAMES = 5  # this many frames in a row without an increasing PTS: it has none
MAX_RESETS = 5  # more restarts than this within one window: the PTS are not a clock


@dataclass(frozen=True)
class Stamp:
    """One frame's capture time (us, autopilot clock).

    ``from_pts``: stamped from the PTS (False: ``arrival - min_latency``). ``note``: what the
    estimator changed on this frame (a reset, giving up), for the operator's log; else None.
    """

    capture_us: int
    from_pts: bool
    note: str | None = None


class StreamClock:
    """Maps stream PTS (us, the camera's clock) to capture times on the autopilot clock (us).

    ``min_latency_us``: the stream's minimum latency, capture to arrival (us), subtracted from
    the fastest path the window has seen. Feed every frame to :meth:`stamp` in arrival order.
    """

    def __init__(
        self,
        min_latency_us: int,
        window_us: int = WINDOW_US,
        jump_us: int = JUMP_US,
        probe_frames: int = PROBE_FRAMES,
    ) -> None:
        if window_us <= 0 or jump_us <= 0 or probe_frames < 1:
            raise ValueError("need window_us > 0, jump_us > 0 and probe_frames >= 1")
        self.min_latency_us = int(min_latency_us)
        self.window_us = int(window_us)
        self.jump_us = int(jump_us)
        self.probe_frames = int(probe_frames)
        # Monotonic queue: (arrival_us, arrival - pts) with increasing delays; front = minimum.
        self._window: deque[tuple[int, int]] = deque()
        self._prev: tuple[int, int] | None = None  # last (pts_us, arrival_us) in the window
        self._stuck = 0  # frames in a row whose PTS did not increase
        self._reset_times: list[int] = []  # arrival times (us) of the recent restarts
        self.resets = 0
        self.gave_up = False

    @property
    def offset_us(self) -> int | None:
        """The window's smallest ``arrival - pts`` (us): clock offset plus minimum latency."""
        return self._window[0][1] if self._window else None

    def _arrival_only(self, arrival_us: int, note: str | None = None) -> Stamp:
        return Stamp(arrival_us - self.min_latency_us, False, note)

    def _add(self, pts_us: int, arrival_us: int) -> None:
        delay = arrival_us - pts_us
        while self._window and self._window[-1][1] >= delay:
            self._window.pop()
        self._window.append((arrival_us, delay))
        while self._window[0][0] < arrival_us - self.window_us:
            self._window.popleft()
        self._prev = (pts_us, arrival_us)

    def _from_window(self, pts_us: int, note: str | None = None) -> Stamp:
        assert self._window
        return Stamp(pts_us + self._window[0][1] - self.min_latency_us, True, note)

    def _give_up(self, arrival_us: int, why: str) -> Stamp:
        self.gave_up = True
        self._window.clear()
        note = f"{why}: stamping every frame on arrival minus capture_latency_s"
        return self._arrival_only(arrival_us, note)

    def stamp(self, pts_us: int | None, arrival_us: int) -> Stamp:
        """Capture time of a frame with PTS ``pts_us`` (None: none) arriving at ``arrival_us``.

        Both in us; ``arrival_us`` on the autopilot clock (an estimate that may step back a
        little; a step back of more than ``jump_us`` is a restart of that clock).
        """
        if self.gave_up:
            return self._arrival_only(arrival_us)
        prev = self._prev
        if pts_us is None or pts_us < 0 or (prev is not None and pts_us == prev[0]):
            self._stuck += 1
            if self._stuck >= self.probe_frames:
                shown = "none" if pts_us is None else f"{pts_us / 1e3:.1f} ms"
                why = f"no usable PTS ({self._stuck} frames without an increase, last {shown})"
                return self._give_up(arrival_us, why)
            return self._arrival_only(arrival_us)
        if prev is None:
            self._add(pts_us, arrival_us)
            return self._from_window(pts_us)
        d_pts, d_arrival = pts_us - prev[0], arrival_us - prev[1]
        why = None
        if d_pts < 0:
            why = f"PTS went back {-d_pts / 1e6:.3f} s"
        elif d_arrival < -self.jump_us:  # smaller steps back are the clock estimate's noise
            why = f"the autopilot clock went back {-d_arrival / 1e6:.3f} s"
        elif abs(d_pts - d_arrival) > self.jump_us:
            why = f"PTS advanced {d_pts / 1e6:.3f} s, arrivals {d_arrival / 1e6:.3f} s"
        if why is None:
            self._stuck = 0
            self._add(pts_us, arrival_us)
            return self._from_window(pts_us)
        self._stuck = 0 if d_pts > 0 else self._stuck + 1
        self.resets += 1
        recent = [t for t in self._reset_times if arrival_us - self.window_us <= t <= arrival_us]
        self._reset_times = [*recent, arrival_us]
        if len(self._reset_times) > MAX_RESETS:
            why = f"PTS restarted {len(self._reset_times)} times in {self.window_us / 1e6:g} s"
            return self._give_up(arrival_us, why)
        self._window.clear()
        self._add(pts_us, arrival_us)
        return self._from_window(pts_us, f"{why} (stream restarted?): re-learning its clock")
