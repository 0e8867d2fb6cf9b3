"""When the camera exposes: frame k at ``t0 + k / frame_rate_hz`` of simulation time.

Capture times come from the frame index, not from accumulating ``1/rate`` or from the time
the sim loop happened to look, so they neither drift nor jitter with the physics step.
"""

from __future__ import annotations

import math


class FrameClock:
    """Capture schedule at ``rate_hz`` (Hz) starting at sim time ``t0`` (s)."""

    def __init__(self, rate_hz: float, t0: float = 0.0) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = rate_hz
        self.t0 = t0
        self._next_index = 0

    @property
    def next_capture_time(self) -> float:
        """Sim time (s) of the next exposure."""
        return self.t0 + self._next_index / self.rate_hz

    def due(self, t: float) -> float | None:
        """The capture time (s) of the frame due by sim time ``t``, or None if none is due.

        Call it once per sim step: when steps are coarser than frames, the frames missed in
        between are skipped (a camera cannot expose in the past), and the newest is returned.
        """
        # A tolerance of 1e-9 s absorbs float error in t accumulated by the sim loop.
        index = math.floor((t - self.t0) * self.rate_hz + 1e-9)
        if index < self._next_index:
            return None
        self._next_index = index + 1
        return self.t0 + index / self.rate_hz
