"""The whole push on the vehicle (m/s^2, NED): its velocity's change less the thrust's
acceleration (from its attitude and the vertical commands).

In attitude output it is what :mod:`companion.estimation.disturbance` estimates from the inputs
sent; in velocity output that estimate is only the shortfall of the autopilot's own velocity
loop, whose integrator holds the rest, while the attitude still carries the whole push. What
uses it: the settled coordinates (a vehicle hovering tilted into a push is still, its
acceleration the thrust's plus the push) and, in velocity output, the real-image rows' tilt.
An autopilot's attitude estimate error counts as push here (the thrust is taken from the
attitude the autopilot reports), as it does in the disturbance estimate.
"""

from __future__ import annotations

import numpy as np

from companion.estimation.disturbance import DisturbanceConfig, DisturbanceObserver


class PushObserver:
    """A :class:`DisturbanceObserver` fed with the thrust's acceleration, integrated by
    trapezoids between ticks; seeded at each engagement from the attitude the autopilot's
    hold left the vehicle in."""

    def __init__(self, cfg: DisturbanceConfig) -> None:
        self._observer = DisturbanceObserver(cfg)
        self.reset()

    def reset(self) -> None:
        """A new engagement: nothing known, the next tick seeds (:meth:`seed_pending`)."""
        self._observer.reset()
        self._last: tuple[int, np.ndarray] | None = None
        self.seed_pending = True

    @property
    def estimate(self) -> np.ndarray:
        """(3,) m/s^2, NED (zero when the disturbance observer is disabled)."""
        return self._observer.estimate

    def seed(self, thrust_ned: np.ndarray) -> np.ndarray:
        """Seed from the thrust's acceleration ``thrust_ned`` (m/s^2, NED) of a vehicle the
        autopilot has held still: the push is minus its horizontal part (the vertical one is
        unknown: none). Returns the seed."""
        push = -np.array([thrust_ned[0], thrust_ned[1], 0.0])
        self._observer.seed(push)
        self.seed_pending = False
        return self._observer.estimate

    def update(self, t_us: int, thrust_ned: np.ndarray, v_ned: np.ndarray) -> None:
        """A tick at ``t_us`` (autopilot us): the thrust's acceleration ``thrust_ned`` (m/s^2)
        and the velocity ``v_ned`` (m/s, the estimate less its measured error), both NED."""
        a = np.asarray(thrust_ned, dtype=float)
        if self._last is not None:
            t0, a0 = self._last
            self._observer.commanded(0.5 * (a0 + a), (t_us - t0) / 1e6)
        self._last = (t_us, a)
        self._observer.update(t_us, v_ned)
