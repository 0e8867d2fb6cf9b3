"""The autopilot's clock seen from the companion: local monotonic seconds -> autopilot us.

Every timestamped message (``time_boot_ms``, ``time_usec``) received at local time ``t`` says
the autopilot clock at ``t`` was *at least* its stamp (it was stamped before it was sent). A
TIMESYNC reply to our request sent at ``t0`` and received at ``t1`` also says the clock at
``t0`` was *at most* its ``tc1``. The estimate is the line ``ap = c + rate * t`` with ``rate``
fitted to the recent samples (a SITL at ``--speed K`` has rate K; hardware 1) and ``c`` the
upper envelope of the lower bounds (the least delayed message), kept below the upper bounds.
"""

from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np

REBOOT_JUMP_US = 1_000_000  # a stamp this far behind the estimate means the autopilot restarted
MIN_SPAN_S = 0.05  # below this local span the fitted rate is noise: assume real time
# Until the rate is known, paced loops assume a clock this fast: sending a setpoint too often
# is harmless, too rarely trips the autopilot's offboard-loss failsafe.
PACING_RATE_UNKNOWN = 10.0
RATE_LIMITS = (0.05, 100.0)  # pacing never trusts a rate outside this (a stalled or wild fit)


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float] | None:
    """Least-squares line ``y = k x + b`` as (k, b); None if x does not vary. Closed form:
    np.polyfit's SVD cost ten times more on a few hundred samples."""
    mx, my = float(x.sum()) / x.size, float(y.sum()) / y.size  # ndarray.mean costs 10 us
    dx = x - mx
    sxx = float(dx @ dx)
    if sxx <= 0.0:
        return None
    k = float(dx @ y) / sxx  # sum(dx) = 0: dx . (y - my) = dx . y
    return k, my - k * mx


class AutopilotClock:
    """Maps local monotonic time (s) to the autopilot's boot clock (us).

    ``window_s`` of samples fit the rate; the offset comes from the last ``offset_window_s``
    (the rate of a loaded SITL wanders, so old envelope points would drag the offset). The fit
    is refreshed at most every ``refit_s`` local seconds; in between, the estimate never falls
    below the newest stamp already received (it is a hard lower bound).
    """

    def __init__(
        self,
        window_s: float = 3.0,
        offset_window_s: float = 0.5,
        refit_s: float = 0.05,
        max_samples: int = 6000,
    ) -> None:
        if not 0 < offset_window_s <= window_s or max_samples < 2 or refit_s < 0:
            raise ValueError("need 0 < offset_window_s <= window_s, max_samples >= 2, refit >= 0")
        self.window_s = float(window_s)
        self.offset_window_s = float(offset_window_s)
        self.refit_s = float(refit_s)
        self._lower: deque[tuple[float, float]] = deque(maxlen=max_samples)
        self._upper: deque[tuple[float, float]] = deque(maxlen=64)
        self._fit: tuple[float, float] | None = None  # (rate, ap_us at local 0)
        self._fit_at = -math.inf
        self._newest: tuple[float, float] | None = None  # newest (local_s, ap_us) lower bound
        self.resets = 0

    def __len__(self) -> int:
        return len(self._lower)

    def reset(self) -> None:
        self._lower.clear()
        self._upper.clear()
        self._fit = None
        self._fit_at = -math.inf
        self._newest = None

    def _check_reboot(self, local_s: float, ap_us: float) -> None:
        if self._newest is not None and ap_us < self._newest[1] - REBOOT_JUMP_US:
            self.reset()
            self.resets += 1

    def _prune(self, newest_s: float) -> None:
        horizon = newest_s - self.window_s
        while len(self._lower) > 2 and self._lower[0][0] < horizon:
            self._lower.popleft()
        while self._upper and self._upper[0][0] < horizon:
            self._upper.popleft()

    def add_stamp(self, local_s: float, ap_us: float) -> None:
        """A message stamped ``ap_us`` (autopilot us) was received at ``local_s`` (monotonic s)."""
        self._check_reboot(local_s, ap_us)
        sample = (float(local_s), float(ap_us))
        self._lower.append(sample)
        if self._newest is None or sample[1] >= self._newest[1]:
            self._newest = sample
        self._prune(local_s)
        # Refit here, as telemetry arrives, not lazily in estimate(): the first estimate
        # after a refit was due used to pay for it, and that estimate was often the control
        # tick's own (0.3 ms of fit, up to 0.9 ms after idling, on the frame's latency).
        if self._fit is None or local_s - self._fit_at >= self.refit_s:
            self._fit = self._solve()
            self._fit_at = local_s

    def add_timesync(self, sent_s: float, received_s: float, ap_us: float) -> None:
        """Our TIMESYNC sent at ``sent_s`` came back at ``received_s`` stamped ``ap_us``."""
        if received_s < sent_s:
            raise ValueError("TIMESYNC reply received before its request was sent")
        self._check_reboot(received_s, ap_us)  # before the bound, which a restart would clear
        self._upper.append((float(sent_s), float(ap_us)))
        self.add_stamp(received_s, ap_us)

    def _solve(self) -> tuple[float, float] | None:
        n = len(self._lower)
        if not n:
            return None
        # fromiter over the flattened pairs: np.array on a deque of tuples costs 5x more.
        lo = np.fromiter(itertools.chain.from_iterable(self._lower), float, 2 * n).reshape(n, 2)
        t_ref = lo[-1, 0]
        dt, a = lo[:, 0] - t_ref, lo[:, 1]
        slope = 1e6  # us per local s: real time until the samples span enough
        if self._rate_known(dt):
            fit = _line(dt, a)
            if fit is not None:
                resid = a - (fit[0] * dt + fit[1])
                # Refit on the less delayed half: delays only ever make stamps look late.
                keep = resid >= np.median(resid)
                if keep.sum() >= 2 and np.ptp(dt[keep]) >= MIN_SPAN_S / 2:
                    fit = _line(dt[keep], a[keep]) or fit
                if fit[0] > 0:
                    slope = fit[0]
        recent = dt >= dt[-1] - self.offset_window_s
        c = float(np.max(a[recent] - slope * dt[recent]))
        if self._upper:
            up = np.array(self._upper)
            u = float(np.min(up[:, 1] - slope * (up[:, 0] - t_ref)))
            if u < c:  # bounds crossed by the rate's error: split the difference
                c = 0.5 * (c + u)
        return slope * 1e-6, c - slope * t_ref

    @staticmethod
    def _rate_known(dt: np.ndarray) -> bool:
        return len(dt) >= 3 and dt[-1] - dt[0] >= MIN_SPAN_S

    @property
    def rate_known(self) -> bool:
        """Enough samples span enough time for :attr:`rate` to be measured, not assumed."""
        return len(self._lower) >= 3 and self._lower[-1][0] - self._lower[0][0] >= MIN_SPAN_S

    def _fitted(self) -> tuple[float, float] | None:
        if self._fit is None and self._lower:
            self._fit = self._solve()
            self._fit_at = self._lower[-1][0]
        return self._fit

    @property
    def rate(self) -> float:
        """Autopilot seconds per local second (1.0 until enough samples)."""
        fit = self._fitted()
        return 1.0 if fit is None else fit[0]

    def estimate(self, local_s: float) -> int | None:
        """Autopilot time (us since its boot) at local monotonic ``local_s``; None if no sample."""
        fit = self._fitted()
        if fit is None:
            return None
        rate, c0 = fit
        est = c0 + rate * 1e6 * local_s
        newest = self._newest
        if newest is not None and local_s >= newest[0]:
            est = max(est, newest[1])
        return round(est)

    def local_delay(self, autopilot_s: float) -> float:
        """Local seconds that ``autopilot_s`` autopilot seconds take (for paced loops).

        Before the rate is known this assumes a fast clock (``PACING_RATE_UNKNOWN``): paced
        loops then run early rather than late.
        """
        rate = self.rate if self.rate_known else PACING_RATE_UNKNOWN
        return autopilot_s / min(max(rate, RATE_LIMITS[0]), RATE_LIMITS[1])
