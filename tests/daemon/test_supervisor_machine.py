"""The supervisor's state machine, driven through every path the daemon relies on."""

from __future__ import annotations

from dataclasses import replace

import pytest

from companion.link.modes import FlightMode
from companion.supervisor.config import SupervisorConfig
from companion.supervisor.machine import Action, Observation, State, Supervisor

TICK_US = 100_000


class Driver:
    """Feeds observations every 0.1 s of autopilot time and records actions."""

    def __init__(self, cfg: SupervisorConfig) -> None:
        self.sup = Supervisor(cfg)
        self.t = 0
        self.obs = Observation(
            t_us=0, link_healthy=True, armed=False, in_air=False, mode=FlightMode.HOLD,
            feature_age_s=None, at_pose=False, solver_failures=0, engaged=cfg.auto,
        )  # fmt: skip
        self.actions: list[Action] = []

    def tick(self, n: int = 1, **changes: object) -> Action:
        action = Action.NONE
        for _ in range(n):
            self.t += TICK_US
            self.obs = replace(self.obs, t_us=self.t, **changes)
            action = self.sup.step(self.obs)
            self.actions.append(action)
        return action


def fly_to_servo(d: Driver) -> None:
    assert d.tick() == Action.NONE and d.sup.state == State.WAITING
    assert d.tick() == Action.ARM and d.sup.state == State.ARMING
    d.sup.done()
    assert d.tick(armed=True) == Action.TAKEOFF and d.sup.state == State.TAKING_OFF
    d.tick(mode=FlightMode.TAKEOFF)
    d.sup.done()
    assert d.tick(in_air=True, mode=FlightMode.HOLD) == Action.STREAM_HOLD
    assert d.sup.state == State.PRIMING
    actions = [d.tick() for _ in range(12)]
    assert Action.START_OFFBOARD in actions and actions.count(Action.START_OFFBOARD) == 1
    assert d.tick(mode=FlightMode.OFFBOARD, feature_age_s=0.05) == Action.SERVO
    assert d.sup.state == State.SERVOING


def test_auto_profile_arms_takes_off_primes_and_servos():
    d = Driver(SupervisorConfig(auto=True, prime_s=1.0))
    fly_to_servo(d)
    # Priming streamed hold setpoints for prime_s before asking for OFFBOARD.
    first_offboard = d.actions.index(Action.START_OFFBOARD)
    first_hold = d.actions.index(Action.STREAM_HOLD)
    assert (first_offboard - first_hold) * TICK_US / 1e6 >= 1.0


def test_an_arm_refused_for_now_is_asked_again_until_the_step_timeout():
    # PX4 answers TEMPORARILY_REJECTED for ~5 s after boot, ArduCopter FAILED for ~42 s.
    d = Driver(SupervisorConfig(auto=True, step_timeout_s=10.0))
    d.tick()
    assert d.tick() == Action.ARM
    d.sup.refused(d.t, "arm refused: pre-arm checks")
    assert d.sup.state == State.ARMING
    asked = []
    for _ in range(45):  # 4.5 s: asked again every 2 s
        asked.append(d.tick())
        if asked[-1] == Action.ARM and len(asked) < 40:
            d.sup.refused(d.t, "arm refused: pre-arm checks")
    assert asked.count(Action.ARM) == 2 and asked.index(Action.ARM) == 19
    d.sup.done()
    assert d.tick(armed=True) == Action.TAKEOFF and d.sup.state == State.TAKING_OFF
    # Refused until the step timeout: then it gives up, exit 1.
    d = Driver(SupervisorConfig(auto=True, step_timeout_s=5.0))
    d.tick()
    for _ in range(80):
        if d.tick() == Action.ARM:
            d.sup.refused(d.t, "arm refused: pre-arm checks")
    assert d.sup.state == State.DONE and d.sup.exit_code == 1
    assert d.actions.count(Action.ARM) == 3  # at 0, 2 and 4 s of the 5 s step


def test_without_auto_it_never_arms_nor_takes_over():
    d = Driver(SupervisorConfig(auto=False))
    d.tick(20)
    d.tick(20, armed=True, in_air=True)
    assert Action.ARM not in d.actions
    assert set(d.actions) == {Action.NONE}
    assert d.sup.state == State.WAITING


def test_target_lost_holds_then_reacquires():
    d = Driver(SupervisorConfig(auto=True, t_lost_s=0.5, t_abort_s=5.0))
    fly_to_servo(d)
    assert d.tick(3, feature_age_s=0.6) == Action.STREAM_HOLD
    assert d.sup.state == State.TARGET_LOST
    assert d.tick(feature_age_s=0.05) == Action.SERVO
    assert d.sup.state == State.SERVOING


@pytest.mark.parametrize(("abort", "expected"), [("hold", Action.HAND_BACK), ("land", Action.LAND)])
def test_target_lost_too_long_aborts(abort: str, expected: Action):
    d = Driver(SupervisorConfig(auto=True, t_abort_s=2.0, abort_action=abort))
    fly_to_servo(d)
    actions = [d.tick(feature_age_s=1.0 + 0.1 * i) for i in range(25)]
    assert expected in actions
    assert (actions.index(expected) + 1) * TICK_US / 1e6 == pytest.approx(2.0, abs=0.15)
    assert d.sup.state == State.ABORTING
    d.sup.done()
    d.tick()
    assert d.sup.state == State.DONE


def test_vehicle_found_out_of_offboard_at_the_hand_back_stays_with_the_pilot():
    d = Driver(SupervisorConfig(auto=True, converged_dwell_s=0.3, on_converged="hold"))
    fly_to_servo(d)
    actions = [d.tick(feature_age_s=0.05, at_pose=True) for _ in range(6)]
    assert Action.HAND_BACK in actions and d.sup.state == State.FINISHING
    # The last HEARTBEAT still said OFFBOARD; the one the hand-back waited for did not.
    d.sup.left_offboard(d.t, FlightMode.POSITION)
    d.sup.done()  # the hand-back coroutine returned (without commanding)
    assert d.sup.state == State.PILOT_TOOK_OVER
    later = [d.tick(mode=FlightMode.OFFBOARD) for _ in range(30)]
    assert set(later) <= {Action.NONE, Action.EXIT}  # no command, no setpoint
    assert d.sup.state == State.DONE and d.sup.exit_code == 0
    # Outside a hand-back it changes nothing.
    d2 = Driver(SupervisorConfig(auto=True))
    fly_to_servo(d2)
    d2.sup.left_offboard(d2.t, FlightMode.POSITION)
    assert d2.sup.state == State.SERVOING


def test_pilot_takeover_stops_commanding_and_never_takes_back():
    d = Driver(SupervisorConfig(auto=True))
    fly_to_servo(d)
    assert d.tick(mode=FlightMode.POSITION) == Action.STOP_STREAMING
    assert d.sup.state == State.PILOT_TOOK_OVER
    later = [d.tick(mode=FlightMode.OFFBOARD) for _ in range(30)]
    assert Action.SERVO not in later and Action.START_OFFBOARD not in later
    assert d.sup.state == State.DONE


def test_stale_telemetry_stops_commanding_and_resumes_from_the_failsafe_hold():
    d = Driver(SupervisorConfig(auto=True, resume_after_link_loss=True))
    fly_to_servo(d)
    assert d.tick(link_healthy=False) == Action.STOP_STREAMING
    assert d.sup.state == State.LINK_LOST
    assert set(d.tick() for _ in range(10)) == {Action.NONE}
    assert d.tick(link_healthy=True, mode=FlightMode.HOLD) == Action.STREAM_HOLD
    assert d.sup.state == State.PRIMING


def test_stale_telemetry_without_resume_ends():
    d = Driver(SupervisorConfig(auto=True, resume_after_link_loss=False))
    fly_to_servo(d)
    d.tick(link_healthy=False)
    d.tick(link_healthy=True, mode=FlightMode.HOLD)
    assert d.sup.state == State.DONE


def test_solver_failures_hold_until_the_solver_recovers():
    d = Driver(SupervisorConfig(auto=True, max_solver_failures=3))
    fly_to_servo(d)
    assert d.tick(solver_failures=2) == Action.SERVO  # the NMPC's fallback law still flies
    assert d.tick(solver_failures=4) == Action.STREAM_HOLD
    assert d.sup.state == State.SOLVER_HOLD
    assert d.tick(solver_failures=0) == Action.SERVO


def test_converged_after_the_dwell_hands_back():
    d = Driver(SupervisorConfig(auto=True, converged_dwell_s=1.0, on_converged="hold"))
    fly_to_servo(d)
    d.tick(5, at_pose=True)
    d.tick(at_pose=False)  # leaving the set restarts the dwell
    actions = [d.tick(at_pose=True) for _ in range(12)]
    assert Action.HAND_BACK in actions
    assert actions.index(Action.HAND_BACK) == 10  # 1.0 s after re-entering
    assert d.sup.state == State.FINISHING


def test_converged_continue_keeps_servoing():
    d = Driver(SupervisorConfig(auto=True, converged_dwell_s=0.5, on_converged="continue"))
    fly_to_servo(d)
    actions = [d.tick(at_pose=True) for _ in range(20)]
    assert set(actions) == {Action.SERVO}
    assert d.sup.state == State.CONVERGED


def test_stop_request_hands_back_then_exits_after_linger():
    d = Driver(SupervisorConfig(auto=True, linger_s=0.5))
    fly_to_servo(d)
    assert d.tick(stop_requested=True) == Action.HAND_BACK
    assert d.sup.state == State.STOPPING
    d.sup.done()
    d.tick()
    assert d.sup.state == State.DONE
    assert d.tick(6) == Action.EXIT
    assert d.sup.exit_code == 0


def test_failed_command_ends_with_a_non_zero_exit():
    d = Driver(SupervisorConfig(auto=True))
    d.tick()
    assert d.tick() == Action.ARM
    d.sup.failed(d.t, "arming denied")
    assert d.sup.state == State.DONE and d.sup.exit_code == 1


def test_every_transition_is_recorded_with_a_reason():
    d = Driver(SupervisorConfig(auto=True))
    seen = []
    d.sup.on_transition = lambda old, new, why: seen.append((old, new, why))
    fly_to_servo(d)
    assert [new for _, new, _ in seen] == [
        State.WAITING, State.ARMING, State.TAKING_OFF, State.PRIMING, State.SERVOING,
    ]  # fmt: skip
    assert all(why for _, _, why in seen)


def test_alternating_lost_and_solver_hold_still_aborts():
    d = Driver(SupervisorConfig(auto=True, t_abort_s=2.0, max_solver_failures=3))
    fly_to_servo(d)
    actions = []
    for i in range(40):
        lost = i % 4 < 2
        actions.append(d.tick(feature_age_s=0.9 if lost else 0.05, solver_failures=5))
        if d.sup.state == State.ABORTING:
            break
    assert d.sup.state == State.ABORTING
    assert len(actions) * TICK_US / 1e6 == pytest.approx(2.0, abs=0.25)


def test_a_gcs_start_engages_a_waiting_companion_and_stop_hands_back_and_waits():
    d = Driver(SupervisorConfig(auto=False, prime_s=0.3))
    d.tick(5, armed=True, in_air=True)
    assert d.sup.state == State.WAITING and set(d.actions) == {Action.NONE}
    assert d.tick(engaged=True) == Action.STREAM_HOLD  # the GCS said start
    assert d.sup.state == State.PRIMING
    assert Action.START_OFFBOARD in [d.tick() for _ in range(5)]
    assert d.tick(mode=FlightMode.OFFBOARD, feature_age_s=0.05) == Action.SERVO
    assert d.tick(engaged=False) == Action.HAND_BACK  # the GCS said stop
    assert d.sup.state == State.STOPPING
    d.sup.done()
    d.tick(mode=FlightMode.HOLD)
    assert d.sup.state == State.WAITING  # not done: the next start resumes
    assert d.tick(3) == Action.NONE
    assert d.tick(engaged=True) == Action.STREAM_HOLD
    assert Action.ARM not in d.actions  # never arms without supervisor.auto


def test_auto_profile_disengaged_never_arms():
    d = Driver(SupervisorConfig(auto=True))
    d.obs = replace(d.obs, engaged=False)
    d.tick(10)
    assert Action.ARM not in d.actions


def engage_without_target(cfg: SupervisorConfig, height_m: float | None) -> Driver:
    """A vehicle hovering at ``height_m`` with the target out of view; the servo engages."""
    d = Driver(cfg)
    d.tick(2, armed=True, in_air=True, height_m=height_m)
    assert d.sup.state == State.PRIMING
    d.tick(15)
    return d


SEARCH = SupervisorConfig(auto=True, search_climb_m_s=0.5, takeoff_altitude_m=3.0, t_abort_s=2.0)


def test_engaged_without_the_target_climbs_and_servos_once_it_is_seen():
    d = engage_without_target(SEARCH, 1.5)
    assert d.tick(mode=FlightMode.OFFBOARD) == Action.SEARCH
    assert d.sup.state == State.SEARCHING
    # Still below the search height long after t_abort: climbing, not aborting.
    assert {d.tick(height_m=1.5 + 0.05 * i) for i in range(25)} == {Action.SEARCH}
    assert d.tick(height_m=2.8, feature_age_s=0.05) == Action.SERVO
    assert d.sup.state == State.SERVOING
    # Lost again mid-servo: the specified hold, not another climb.
    assert d.tick(3, feature_age_s=0.9) == Action.STREAM_HOLD
    assert d.sup.state == State.TARGET_LOST


def test_search_holds_at_its_height_then_aborts_after_t_abort():
    d = engage_without_target(SEARCH, 1.5)
    d.tick(mode=FlightMode.OFFBOARD)
    d.tick(5)
    actions = [d.tick(height_m=2.97) for _ in range(25)]  # within SEARCH_TOL_M of 3 m
    assert actions[0] == Action.STREAM_HOLD
    assert Action.HAND_BACK in actions
    assert (actions.index(Action.HAND_BACK) + 1) * TICK_US / 1e6 == pytest.approx(2.0, abs=0.15)
    assert d.sup.state == State.ABORTING


def test_search_without_a_height_holds_and_a_climb_that_never_arrives_aborts():
    d = engage_without_target(SEARCH, None)
    assert d.tick(mode=FlightMode.OFFBOARD) == Action.STREAM_HOLD  # no height: no climb
    assert d.sup.state == State.SEARCHING
    d = engage_without_target(SEARCH, 1.0)
    d.tick(mode=FlightMode.OFFBOARD)
    # Stuck at 1 m: the climb should take 6 s (3 m at 0.5 m/s), + t_abort = 8 s, then abort.
    actions = [d.tick() for _ in range(90)]
    assert Action.HAND_BACK in actions and d.sup.state == State.ABORTING
    assert (actions.index(Action.HAND_BACK) + 2) * TICK_US / 1e6 == pytest.approx(8.0, abs=0.15)


def test_without_search_an_engagement_without_the_target_holds_where_it_is():
    d = engage_without_target(SupervisorConfig(auto=True), 1.5)
    assert d.tick(mode=FlightMode.OFFBOARD) == Action.STREAM_HOLD
    assert d.tick() == Action.STREAM_HOLD and d.sup.state == State.TARGET_LOST


def test_a_target_lost_before_any_frame_since_the_engagement_searches_once():
    # Engaged on a frame 0.45 s old (captured before the engagement), then no valid frame.
    d = engage_without_target(SEARCH, 1.2)
    assert d.tick(mode=FlightMode.OFFBOARD, feature_age_s=0.45) == Action.SERVO
    assert d.sup.state == State.SERVOING
    assert d.tick(feature_age_s=0.55) == Action.SEARCH
    assert d.sup.state == State.SEARCHING
    assert d.tick(height_m=1.5) == Action.SEARCH
    # Found on the climb; lost again: the specified hold this time, no second search.
    assert d.tick(height_m=2.0, feature_age_s=0.05) == Action.SERVO
    assert d.tick(feature_age_s=0.6) == Action.STREAM_HOLD
    assert d.sup.state == State.TARGET_LOST


def test_a_target_seen_since_the_engagement_and_lost_holds_where_it_is():
    d = engage_without_target(SEARCH, 1.2)
    assert d.tick(mode=FlightMode.OFFBOARD, feature_age_s=0.45) == Action.SERVO
    assert d.tick(feature_age_s=0.05) == Action.SERVO  # a frame from after the engagement
    # Then none: that frame ages past t_lost.
    assert [d.tick(feature_age_s=0.05 + 0.1 * i) for i in range(1, 5)] == [Action.SERVO] * 4
    assert d.tick(feature_age_s=0.55) == Action.STREAM_HOLD
    assert d.sup.state == State.TARGET_LOST


def test_without_search_a_target_lost_right_after_the_engagement_holds():
    d = engage_without_target(SupervisorConfig(auto=True), 1.2)
    assert d.tick(mode=FlightMode.OFFBOARD, feature_age_s=0.45) == Action.SERVO
    assert d.tick(feature_age_s=0.55) == Action.STREAM_HOLD
    assert d.sup.state == State.TARGET_LOST
