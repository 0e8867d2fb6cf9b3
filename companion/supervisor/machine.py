"""The supervisor's state machine, as a pure function of what the companion observes.

``Supervisor.step(obs)`` returns the :class:`Action` to carry out now; the daemon performs it
(commands are asynchronous) and reports back with :meth:`Supervisor.done` or
:meth:`Supervisor.failed`. Every transition is logged with its reason. Times are autopilot
microseconds, so the machine behaves the same against a SITL running 10x faster than real time.

States (see :class:`State`): CONNECTING -> WAITING -> [ARMING -> TAKING_OFF] -> PRIMING ->
[SEARCHING ->] SERVOING <-> TARGET_LOST / SOLVER_HOLD -> CONVERGED -> FINISHING -> DONE
(SEARCHING: engaged without the target in view, climbing to look for it), and the exits:
LINK_LOST (telemetry stale: stop commanding), PILOT_TOOK_OVER (someone left OFFBOARD: stop
at once, never take it back), ABORTING (target lost too long), STOPPING (SIGINT/SIGTERM).
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

from companion.link.modes import FlightMode
from companion.supervisor.config import SupervisorConfig

log = logging.getLogger("companion.supervisor")


class State(enum.StrEnum):
    CONNECTING = "connecting"
    WAITING = "waiting"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    PRIMING = "priming"
    SEARCHING = "searching"
    SERVOING = "servoing"
    TARGET_LOST = "target_lost"
    SOLVER_HOLD = "solver_hold"
    CONVERGED = "converged"
    FINISHING = "finishing"
    ABORTING = "aborting"
    LINK_LOST = "link_lost"
    PILOT_TOOK_OVER = "pilot_took_over"
    STOPPING = "stopping"
    DONE = "done"


class Action(enum.StrEnum):
    """What the daemon must do this tick."""

    NONE = "none"  # nothing to send (not commanding)
    ARM = "arm"
    TAKEOFF = "takeoff"
    STREAM_HOLD = "stream_hold"  # stream the hold setpoint (zero velocity / level attitude)
    START_OFFBOARD = "start_offboard"  # keep streaming hold and request OFFBOARD
    SEARCH = "search"  # stream the search climb (velocity up, level)
    SERVO = "servo"  # stream the NMPC's setpoint
    STOP_STREAMING = "stop_streaming"  # stop sending setpoints at once
    HAND_BACK = "hand_back"  # stop streaming, ask the autopilot to hold position
    LAND = "land"  # stop streaming, ask the autopilot to land
    EXIT = "exit"


# States in which the companion streams setpoints with OFFBOARD active.
COMMANDING = frozenset(
    {
        State.SEARCHING,
        State.SERVOING,
        State.TARGET_LOST,
        State.SOLVER_HOLD,
        State.CONVERGED,
        State.STOPPING,
    }
)
SEARCH_TOL_M = 0.05  # a search climb within this of its height has arrived
ARM_RETRY_S = 2.0  # autopilot s between arm requests the autopilot refused for now


@dataclass(frozen=True)
class Observation:
    """One tick's view: autopilot time ``t_us``; ``feature_age_s`` since the last valid
    feature vector (None if never); ``solver_failures`` consecutive failed solves;
    ``height_m`` above the local origin (m, None if unknown); ``at_pose``: the desired pose is
    reached (the servo's convergence test), which ``converged_dwell_s`` of makes converged."""

    t_us: int
    link_healthy: bool
    armed: bool
    in_air: bool
    mode: FlightMode
    feature_age_s: float | None
    at_pose: bool
    solver_failures: int
    stop_requested: bool = False
    engaged: bool = True  # the GCS's start/stop command (MAV_CMD_USER_1 to the companion)
    height_m: float | None = None


class Supervisor:
    """Holds the state and the timers; ``step`` is called once per control tick."""

    def __init__(self, cfg: SupervisorConfig) -> None:
        self.cfg = cfg
        self.state = State.CONNECTING
        self.reason = "starting"
        self.exit_code = 0
        self._entered_us: int | None = None
        self._pending = False  # an asynchronous command is in flight
        self._arm_retry_us = 0  # a refused arm is asked again from then (autopilot us)
        self._refusal = ""  # the last refusal, logged once
        self._converged_since_us: int | None = None
        self._lost_since_us: int | None = None
        self._stale_since_us: int | None = None
        self._arm_done = False
        self._takeoff_done = False
        self._final_done = False
        self._offboard_asked = False
        self._stop_then_wait = False
        self._servo_ok_us: int | None = None  # last tick spent servoing (not holding)
        self._search_top_us: int | None = None  # when the search climb reached its height
        # When the engagement went straight to SERVOING (None once a search has started): a
        # loss before any frame captured since showed the target searches.
        self._engaged_us: int | None = None
        self.transitions: list[tuple[int, State, State, str]] = []
        self.on_transition = None  # callable(old, new, reason), e.g. STATUSTEXT to the GCS

    # ------------------------------------------------------------------ bookkeeping
    def _go(self, t_us: int, new: State, reason: str) -> None:
        old = self.state
        if new == old:
            return
        self.state = new
        self.reason = reason
        if new == State.PRIMING:
            self._offboard_asked = False
            self._servo_ok_us = None
        self._entered_us = t_us
        self._pending = False
        self.transitions.append((t_us, old, new, reason))
        log.info("supervisor: %s -> %s (%s)", old, new, reason)
        if self.on_transition is not None:
            self.on_transition(old, new, reason)

    def _in_state_s(self, t_us: int) -> float:
        return 0.0 if self._entered_us is None else (t_us - self._entered_us) / 1e6

    def done(self) -> None:
        """The asynchronous action of the current state succeeded."""
        self._pending = False
        if self.state == State.ARMING:
            self._arm_done = True
        elif self.state == State.TAKING_OFF:
            self._takeoff_done = True
        elif self.state in (State.FINISHING, State.ABORTING, State.LINK_LOST, State.STOPPING):
            self._final_done = True

    def left_offboard(self, t_us: int, mode: FlightMode) -> None:
        """The vehicle was found in ``mode``, not OFFBOARD, just before a hand-back: someone
        else took it, and it stays as they left it."""
        self._pending = False
        if self.state in (State.FINISHING, State.ABORTING, State.STOPPING):
            self._go(t_us, State.PILOT_TOOK_OVER, f"vehicle left OFFBOARD ({mode.value})")

    def retry(self) -> None:
        """The asynchronous action failed but may be tried again (OFFBOARD refused once)."""
        self._pending = False

    def refused(self, t_us: int, why: str) -> None:
        """The autopilot refused to arm for now (its pre-arm checks: PX4 answers
        TEMPORARILY_REJECTED until its estimator is ready, about 5 s after boot; ArduCopter
        FAILED until its EKF uses GPS, about 42 s): ask again ``ARM_RETRY_S`` later, until
        ``step_timeout_s`` in the state."""
        self._pending = False
        self._arm_retry_us = t_us + int(ARM_RETRY_S * 1e6)
        if why != self._refusal:
            self._refusal = why
            log.info("supervisor: %s; asking again every %.0f s", why, ARM_RETRY_S)

    def failed(self, t_us: int, why: str) -> None:
        """The asynchronous action failed: give up cleanly (exit non-zero) without commanding."""
        self._pending = False
        self.exit_code = 1
        self._go(t_us, State.DONE, why)

    # ------------------------------------------------------------------ the machine
    def step(self, obs: Observation) -> Action:
        """Advance on ``obs``; return what to do now."""
        t = obs.t_us
        s = self.state
        cfg = self.cfg

        if s == State.DONE:
            return Action.EXIT if self._in_state_s(t) >= cfg.linger_s else Action.NONE

        if obs.stop_requested and s not in (State.STOPPING, State.DONE):
            if s in COMMANDING or s == State.PRIMING:
                self._go(t, State.STOPPING, "stop requested: holding and handing back")
            else:
                self._go(t, State.DONE, "stop requested")
                return Action.STOP_STREAMING
            s = self.state

        # The GCS disengaged the servo: hand back, then wait for the next start.
        if not obs.engaged and (s in COMMANDING or s == State.PRIMING) and s != State.STOPPING:
            self._stop_then_wait = True
            self._go(t, State.STOPPING, "disengaged by the GCS: holding and handing back")
            s = self.state

        # Telemetry stale: stop commanding (the autopilot's offboard-loss failsafe takes over).
        quiet = (State.CONNECTING, State.LINK_LOST, State.DONE, State.STOPPING)
        if s not in quiet and not obs.link_healthy:
            self._go(t, State.LINK_LOST, "telemetry stale: stopped commanding")
            return Action.STOP_STREAMING

        # Someone else took the vehicle out of OFFBOARD while we were commanding.
        if s in COMMANDING and s != State.STOPPING and obs.mode != FlightMode.OFFBOARD:
            self._go(t, State.PILOT_TOOK_OVER, f"vehicle left OFFBOARD ({obs.mode.value})")
            return Action.STOP_STREAMING

        if s == State.CONNECTING:
            if obs.link_healthy:
                self._go(t, State.WAITING, "telemetry healthy")
            return Action.NONE

        if s == State.WAITING:
            if obs.armed and obs.in_air:
                if obs.engaged:
                    self._go(t, State.PRIMING, "vehicle flying: priming setpoints")
                    return Action.STREAM_HOLD
                return Action.NONE
            if not obs.armed and not obs.in_air and cfg.auto and obs.engaged:
                self._arm_done = False
                self._arm_retry_us = 0
                self._refusal = ""
                self._go(t, State.ARMING, "on the ground, profile allows arming")
                self._pending = True
                return Action.ARM
            return Action.NONE

        if s == State.ARMING:
            asking = not self._pending and not self._arm_done and t >= self._arm_retry_us
            if asking and self._in_state_s(t) <= cfg.step_timeout_s:
                self._pending = True
                return Action.ARM
            if self._arm_done and obs.armed:
                self._takeoff_done = False
                self._go(t, State.TAKING_OFF, f"armed: taking off to {cfg.takeoff_altitude_m} m")
                self._pending = True
                return Action.TAKEOFF
            return self._timeout(obs, "arming")

        if s == State.TAKING_OFF:
            if self._takeoff_done and obs.in_air and obs.mode == FlightMode.HOLD:
                self._go(t, State.PRIMING, "takeoff complete: priming setpoints")
                return Action.STREAM_HOLD
            return self._timeout(obs, "takeoff")

        if s == State.PRIMING:
            # Only an OFFBOARD we asked for counts: after a link loss the last HEARTBEAT may
            # still say OFFBOARD although the failsafe has long switched the vehicle to hold.
            if obs.mode == FlightMode.OFFBOARD and self._offboard_asked:
                self._lost_since_us = None
                if cfg.search_climb_m_s > 0 and not self._have_target(obs):
                    return self._start_search(obs, "OFFBOARD active, target not in view")
                self._go(t, State.SERVOING, "OFFBOARD active")
                self._engaged_us = t
                return Action.SERVO if self._have_target(obs) else Action.STREAM_HOLD
            if self._in_state_s(t) >= cfg.prime_s and not self._pending:
                self._pending = True
                self._offboard_asked = True
                return Action.START_OFFBOARD
            if self._in_state_s(t) > cfg.prime_s + cfg.step_timeout_s:
                self._go(t, State.DONE, "OFFBOARD was never granted")
                self.exit_code = 1
                return Action.STOP_STREAMING
            return Action.STREAM_HOLD

        if s == State.SEARCHING:
            return self._search(obs)

        if s in (State.SERVOING, State.TARGET_LOST, State.SOLVER_HOLD, State.CONVERGED):
            return self._servo(obs)

        if s == State.STOPPING:
            if self._final_done or self._in_state_s(t) > cfg.step_timeout_s:
                if self._stop_then_wait and not obs.stop_requested:
                    self._stop_then_wait = False
                    self._go(t, State.WAITING, "handed back: waiting for the GCS to start again")
                else:
                    self._go(t, State.DONE, "handed back after stop request")
                return Action.NONE
            if not self._pending:
                self._final_done = False
                self._pending = True
                return Action.HAND_BACK
            return Action.NONE

        if s == State.LINK_LOST:
            if obs.link_healthy:
                if (
                    cfg.resume_after_link_loss
                    and obs.armed
                    and obs.in_air
                    and obs.mode in (FlightMode.HOLD, FlightMode.OFFBOARD, FlightMode.POSITION)
                ):
                    self._go(t, State.PRIMING, "telemetry back: priming to resume")
                    return Action.STREAM_HOLD
                self._go(
                    t, State.DONE, f"telemetry back, vehicle in {obs.mode.value}: not resuming"
                )
            return Action.NONE

        if s == State.PILOT_TOOK_OVER:
            self._go(t, State.DONE, "control stays with the pilot until an explicit restart")
            return Action.NONE

        if s in (State.FINISHING, State.ABORTING):
            if self._final_done or self._in_state_s(t) > cfg.step_timeout_s:
                self._go(t, State.DONE, f"{s.value} complete")
            return Action.NONE

        return Action.NONE

    def _timeout(self, obs: Observation, what: str) -> Action:
        if self._in_state_s(obs.t_us) > self.cfg.step_timeout_s:
            self.failed(obs.t_us, f"{what} did not complete in {self.cfg.step_timeout_s} s")
            return Action.STOP_STREAMING
        return Action.NONE

    def _have_target(self, obs: Observation) -> bool:
        return obs.feature_age_s is not None and obs.feature_age_s <= self.cfg.t_lost_s

    def _never_seen_engaged(self, obs: Observation) -> bool:
        """Searching is on, and the last valid frame was captured before the engagement."""
        if self.cfg.search_climb_m_s <= 0 or self._engaged_us is None:
            return False
        age_s = obs.feature_age_s
        return age_s is not None and obs.t_us - age_s * 1e6 < self._engaged_us

    def _abort(self, t: int, why: str) -> Action:
        action = Action.LAND if self.cfg.abort_action == "land" else Action.HAND_BACK
        self._final_done = False
        self._go(t, State.ABORTING, f"{why}: {action.value}")
        self._pending = True
        return action

    def _start_search(self, obs: Observation, why: str) -> Action:
        self._search_top_us = None
        self._engaged_us = None  # a search ends what an engagement on a stale frame allows
        self._go(
            obs.t_us,
            State.SEARCHING,
            f"{why}: climbing to {self.cfg.search_height_m} m to look for it",
        )
        return self._search(obs)

    def _search(self, obs: Observation) -> Action:
        """Climb until the target is seen; hold at the search height for t_abort_s, then
        abort (also when the climb takes longer than it should: a height that never comes)."""
        t, cfg = obs.t_us, self.cfg
        if self._have_target(obs):
            self._go(t, State.SERVOING, f"target in view at {obs.height_m or 0.0:.2f} m: servoing")
            return Action.SERVO
        climb_s = cfg.search_height_m / cfg.search_climb_m_s
        if self._in_state_s(t) >= climb_s + cfg.t_abort_s:
            return self._abort(t, f"target not found in {self._in_state_s(t):.1f} s of search")
        below = obs.height_m is not None and obs.height_m < cfg.search_height_m - SEARCH_TOL_M
        if below:
            return Action.SEARCH
        if self._search_top_us is None:
            self._search_top_us = t
        if (t - self._search_top_us) / 1e6 >= cfg.t_abort_s:
            return self._abort(
                t, f"target not seen at {cfg.search_height_m} m for {cfg.t_abort_s} s"
            )
        return Action.STREAM_HOLD

    def _servo(self, obs: Observation) -> Action:
        t, cfg, s = obs.t_us, self.cfg, self.state
        if s == State.SERVOING or self._servo_ok_us is None:
            self._servo_ok_us = t
        # Holding (target lost or solver failing, in any alternation) for t_abort_s: abort.
        stalled = (t - self._servo_ok_us) / 1e6 >= cfg.t_abort_s
        if not self._have_target(obs):
            if s == State.SERVOING and self._never_seen_engaged(obs):
                # The engagement judged the target in view on a frame from before it (a
                # restart over a failsafe hold with a point at the edge): it was never seen
                # engaged, so it is treated as an engagement without the target. Once only.
                return self._start_search(
                    obs, "target lost before any frame since the engagement showed it"
                )
            if s != State.TARGET_LOST:
                self._lost_since_us = t
                self._converged_since_us = None
                self._go(t, State.TARGET_LOST, "target lost: holding")
            elif stalled or (t - (self._lost_since_us or t)) / 1e6 >= cfg.t_abort_s:
                return self._abort(t, f"target lost for {cfg.t_abort_s} s")
            return Action.STREAM_HOLD
        if obs.solver_failures > cfg.max_solver_failures:
            self._converged_since_us = None
            self._go(t, State.SOLVER_HOLD, f"{obs.solver_failures} solver failures: holding")
            if stalled:
                return self._abort(t, f"no good solve for {cfg.t_abort_s} s")
            return Action.STREAM_HOLD
        if s in (State.TARGET_LOST, State.SOLVER_HOLD):
            self._go(
                t, State.SERVOING, "target reacquired" if s == State.TARGET_LOST else "solver ok"
            )
        if obs.at_pose:
            if self._converged_since_us is None:
                self._converged_since_us = t
            if (t - self._converged_since_us) / 1e6 >= cfg.converged_dwell_s:
                if self.state != State.CONVERGED:
                    self._go(t, State.CONVERGED, f"at the pose for {cfg.converged_dwell_s} s")
                if cfg.on_converged != "continue":
                    action = Action.LAND if cfg.on_converged == "land" else Action.HAND_BACK
                    self._final_done = False
                    self._go(t, State.FINISHING, f"converged: {action.value}")
                    self._pending = True
                    return action
        else:
            self._converged_since_us = None
            if self.state == State.CONVERGED:
                self._go(t, State.SERVOING, "left the terminal set")
        return Action.SERVO
