"""Attitude history: the vehicle's attitude at a frame's capture time (autopilot clock).

Samples are quaternions ``(w, x, y, z)`` of body FRD -> NED with their time (us since boot,
the autopilot's ``time_boot_ms`` * 1000 or ``time_usec``). :meth:`AttitudeHistory.at`
slerps between the two samples around the query time.

Policy for times outside the history:
- older than the oldest sample: :class:`AttitudeTooOldError` (the history was too short, or the
  frame is stale; never guess);
- newer than the newest sample by at most ``max_extrapolation_us``: the newest sample, held
  (a frame is often a little newer than the last telemetry; extrapolating with rates would
  amplify their noise);
- newer than that: :class:`AttitudeTooNewError` (telemetry has stalled);
- no samples at all: :class:`AttitudeUnavailableError`.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque

import numpy as np

from companion.vision.geometry import slerp


class AttitudeLookupError(LookupError):
    """No trustworthy attitude for the requested time."""


class AttitudeUnavailableError(AttitudeLookupError):
    """The history holds no sample yet."""


class AttitudeTooOldError(AttitudeLookupError):
    """The requested time is older than the oldest sample kept."""


class AttitudeTooNewError(AttitudeLookupError):
    """The requested time is newer than the newest sample by more than the allowed hold."""


class AttitudeHistory:
    """Time-ordered attitude samples covering the last ``history_us`` (us).

    Thread-safe: telemetry may append in the event loop while a worker thread looks up a
    frame's attitude.
    """

    def __init__(self, history_us: int = 2_000_000, max_extrapolation_us: int = 50_000) -> None:
        if history_us <= 0 or max_extrapolation_us < 0:
            raise ValueError("history_us must be > 0 and max_extrapolation_us >= 0")
        self.history_us = int(history_us)
        self.max_extrapolation_us = int(max_extrapolation_us)
        self._times: deque[int] = deque()
        self._quats: deque[np.ndarray] = deque()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._times)

    @property
    def span_us(self) -> tuple[int, int] | None:
        """(oldest, newest) sample times in us, or None when empty."""
        with self._lock:
            return (self._times[0], self._times[-1]) if self._times else None

    def append(self, time_us: int, quat_wxyz: np.ndarray | tuple[float, ...]) -> bool:
        """Add a sample; returns False (and ignores it) if not newer than the newest sample.

        Telemetry over UDP can arrive out of order; a late sample is dropped rather than
        reordering the history.
        """
        q = np.asarray(quat_wxyz, dtype=float).reshape(4)
        norm = float(np.linalg.norm(q))
        if not np.isfinite(norm) or norm < 1e-6:
            raise ValueError(f"not a rotation quaternion: {q.tolist()}")
        t = int(time_us)
        with self._lock:
            if self._times and t <= self._times[-1]:
                return False
            self._times.append(t)
            self._quats.append(q / norm)
            horizon = t - self.history_us
            while len(self._times) > 2 and self._times[1] <= horizon:
                self._times.popleft()
                self._quats.popleft()
        return True

    def at(self, time_us: int) -> np.ndarray:
        """Unit quaternion (w, x, y, z), body FRD -> NED, at ``time_us`` (see module policy)."""
        with self._lock:
            return self._at(int(time_us))

    def _at(self, t: int) -> np.ndarray:
        if not self._times:
            raise AttitudeUnavailableError("no attitude sample received yet")
        oldest, newest = self._times[0], self._times[-1]
        if t < oldest:
            raise AttitudeTooOldError(
                f"frame time {t} us is {oldest - t} us older than the attitude history"
                f" ({oldest}..{newest} us)"
            )
        if t >= newest:
            if t - newest > self.max_extrapolation_us:
                raise AttitudeTooNewError(
                    f"frame time {t} us is {t - newest} us newer than the last attitude sample"
                    f" (allowed {self.max_extrapolation_us} us)"
                )
            return self._quats[-1].copy()
        i = bisect.bisect_right(self._times, t)  # times[i-1] <= t < times[i]
        t0, t1 = self._times[i - 1], self._times[i]
        return slerp(self._quats[i - 1], self._quats[i], (t - t0) / (t1 - t0))
