"""Profile section ``supervisor``: when the companion may act, and its failsafe timings."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from companion.schema import check, non_negative, positive


@dataclass(frozen=True)
class SupervisorConfig:
    """Times are seconds of autopilot time (the companion never uses its own clock for them).

    ``auto``: the companion may arm, take off and switch to OFFBOARD by itself (SITL profile);
    without it, it waits for the pilot to arm and take off and for a start command.

    ``search_climb_m_s``: when the servo engages (a start, a restart, a resume after a link
    loss) with the target out of view, climb at this rate (m/s) to ``search_altitude_m`` (m
    above the local origin; null = ``takeoff_altitude_m``), where the camera sees more ground,
    and servo as soon as the target is seen; at that height ``t_abort_s`` without it aborts.
    An engagement on a frame captured before it whose target is lost before a later frame
    shows it searches too (once: a loss after the search holds, as mid-servo).
    0 disables it: the engagement holds where it is, as a target lost mid-servo always does.

    ``step_timeout_s``: how long a step waits for the vehicle: arming or the takeoff not done
    in it, or OFFBOARD not granted ``prime_s`` + it after priming began, gives up (exit 1); a
    hand-back or landing not confirmed in it ends the run anyway.
    """

    auto: bool = False
    takeoff_altitude_m: float = field(default=3.0, metadata=positive())
    prime_s: float = field(default=1.0, metadata=positive())  # setpoints before OFFBOARD
    t_lost_s: float = field(default=0.5, metadata=positive())  # no valid frame -> hold
    t_abort_s: float = field(default=5.0, metadata=positive())  # lost that long -> abort
    abort_action: Literal["hold", "land"] = "hold"
    search_climb_m_s: float = field(default=0.0, metadata=non_negative())
    search_altitude_m: float | None = field(
        default=None, metadata=check(lambda v: v is None or v > 0, "must be > 0 or null")
    )
    resume_after_link_loss: bool = True
    max_solver_failures: int = field(default=3, metadata=positive())
    converged_dwell_s: float = field(default=1.0, metadata=non_negative())
    on_converged: Literal["hold", "land", "continue"] = "hold"
    # After the final action, stay connected this long (for logs), then exit.
    linger_s: float = field(default=1.0, metadata=non_negative())
    step_timeout_s: float = field(default=30.0, metadata=positive())  # arm/takeoff/mode waits

    @property
    def search_height_m(self) -> float:
        """Where a search climbs to (m above the local origin)."""
        return self.takeoff_altitude_m if self.search_altitude_m is None else self.search_altitude_m
