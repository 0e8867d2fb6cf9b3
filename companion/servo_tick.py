"""The servo step: each servo tick's NMPC input, computed, sent and followed on time.

:class:`ServoMixin` holds the methods of :class:`companion.daemon.Companion` that turn a
frame's features and the autopilot's telemetry into the NMPC's state, solve it in the solver's
worker, and fly the result: the setpoint sent at once, the plan's later inputs applied every
delta by its follower, the hold when no input is valid. The pure math is
:mod:`companion.servo`; the state it works on is the companion's, set in ``Companion.__init__``
and declared below.

About 550 lines: the tick's steps (the state settled, the observers fed, the solve, the input
sent and followed, the hold) share that state, and split across modules each would need all
of it.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.control.model import step_numpy
from companion.control.nmpc import RobustNMPC, SolveResult
from companion.control.setpoints import rz, thrust_per_mass, velocity_move
from companion.estimation.disturbance import DisturbanceObserver
from companion.estimation.push import PushObserver
from companion.estimation.velocity_aid import VelocityAid
from companion.link.interface import VehicleLink
from companion.link.modes import arducopter
from companion.link.setpoints import Setpoint, hold_velocity
from companion.profile import Profile
from companion.rotations import yaw_of
from companion.run_stats import Stats
from companion.servo import (
    VerticalLag,
    bridge_features,
    displacement_ned,
    hold_safe_input,
    horizontal_jerk_v,
    measured_accel_v,
    plan_step,
    predict_settled,
    setpoint_for,
    starved_hold_s,
    state_vector,
    window_mean_velocity,
)
from companion.supervisor.machine import State, Supervisor
from companion.vision.attitude import AttitudeLookupError
from companion.vision.config import VisionConfig
from companion.vision.pipeline import FeatureResult, VisionPipeline
from companion.workers import DaemonExecutor

SERVO_STATES = (State.SERVOING, State.CONVERGED)
JERK_SAMPLES = 16  # attitude samples searched for the jerk baseline (>= 20 ms at 100 Hz)
GAP_MEMORY_S = 2.0  # autopilot s over which a late input's gap is forgotten (20 ticks)
SOLVE_BUDGET = 0.9  # of delta (wall time at the autopilot clock's rate): a solve's hard limit


class ServoMixin:
    """The servo tick of :class:`companion.daemon.Companion`, which inherits it."""

    # Set in Companion.__init__ (and self.nmpc in Companion.run).
    profile: Profile
    vision_cfg: VisionConfig
    link: VehicleLink
    pipeline: VisionPipeline
    supervisor: Supervisor
    stats: Stats
    nmpc: RobustNMPC | None
    _solver_pool: DaemonExecutor
    _feature: FeatureResult | None
    _last_u: np.ndarray
    _last_sent: np.ndarray
    _vertical: VerticalLag
    _aid: VelocityAid
    _disturbance: DisturbanceObserver
    _push: PushObserver
    _sent_h_ned: np.ndarray
    _sent_us: int | None
    _applied_us: int | None
    _gap_s: float
    _last_result: SolveResult | None
    _solving: asyncio.Future[SolveResult] | None
    _last_result_us: int
    _plan_measured_us: int
    _plan_gen: int
    _follower: asyncio.Task[None] | None
    _solver_failures: int
    _feature_marks: tuple[int | None, int | None]
    _pending_marks: tuple[int | None, ...] | None
    _tick_on_frame: bool
    _last_solved_frame: int
    _last_report_us: int

    if TYPE_CHECKING:
        # Companion's: the plan's follower is one of the tasks it owns and cancels.
        def _spawn(self, coro: Any, name: str) -> asyncio.Task[Any]: ...

    async def _servo(self, now_us: int, row: dict[str, Any]) -> None:
        feat = self._feature
        st = self.link.state
        assert feat is not None and feat.s is not None and self.nmpc is not None
        if st.velocity_ned is None or st.attitude is None:
            self._applied_us = None
            self.link.set_setpoint(self._hold_setpoint())
            return
        yaw = yaw_of(st.attitude.q)
        x_measured = state_vector(feat.s, self._velocity_ned(), yaw)
        x = x_measured.copy()
        cfg = self.profile
        self._observe_push(now_us, yaw)
        if cfg.servo.predict_latency:
            x[:4] = self._bridged_features(feat, yaw, now_us)
            x = self._settled(x, now_us, yaw)
        self._observe_disturbance(now_us, rz(yaw) @ x[4:7])
        if cfg.servo.predict_latency and cfg.servo.actuation_delay_s > 0:
            x = step_numpy(x, self._last_u, cfg.desired.height_m, cfg.servo.actuation_delay_s, 2)
        # When the state was measured: the frame's capture beyond the camera's own minimum
        # latency (which every frame has and the servo bridges), or the velocity estimate's
        # stamp, whichever is older.
        latency_us = round(self.vision_cfg.source.capture_latency_s * 1e6)
        measured_us = min(feat.capture_time_us + latency_us, st.velocity_time_us or now_us)
        if (now_us - measured_us) / 1e6 > cfg.servo.max_state_age_s:
            # A starved companion (frames or telemetry late) computes nothing for a state this
            # old: a plan still valid flies on (its follower), else the autopilot holds.
            self.stats.stale_ticks += 1
            result, late = None, True
        else:
            result, late = await self._solve(x, now_us, self._input_offset(yaw), self._tilt(yaw))
        solved_us = self.link.autopilot_time_us()
        if result is not None:
            st_ = self.stats
            st_.solves += 1
            st_.solve_ms.append(result.solve_time_s * 1e3)
            st_.solve_cpu_ms.append(result.solve_cpu_s * 1e3)
            if result.used_fallback:
                st_.fallbacks += 1
                self._solver_failures += 1
            else:
                self._solver_failures = 0
        if result is None or late:
            # The plan's input for when this setpoint leaves, not for the tick's start: a late
            # solve returns a budget later, after the follower may have moved on.
            t_us = now_us if solved_us is None else solved_us
            planned = self._plan_input(t_us)
            if planned is None:
                self._hold(t_us)
                row.update({"status": "hold", "late": 1, "frame": feat.frame_number})
                return
            u = planned
        else:
            t_us = now_us
            u = result.u
            self._last_result = result
            self._last_result_us = now_us
            self._plan_measured_us = measured_us
        sent = self._apply_input(t_us, u, yaw, x[4:7])
        # A velocity target starts from the measured velocity: the autopilot's velocity loop
        # closes on that, not on the NMPC's lag-settled one.
        sp = self._setpoint(u, sent, x_measured, yaw)
        # Latency is that of a tick a new frame triggered; a tick on the deadline or at a
        # transition (the first servo tick) flies the last features but waited for no frame.
        if self._tick_on_frame and feat.frame_number != self._last_solved_frame:
            self._pending_marks = (feat.capture_time_us, *self._feature_marks, now_us, solved_us)
            self._last_solved_frame = feat.frame_number
        self.link.set_setpoint(sp)
        # A late tick leaves the plan's follower running, so that the plan's later inputs
        # still take over on time: cancelling it held this tick's input until the next tick
        # (up to 1.2 delta, often at the input bound) and picked it by rounding, up to half
        # a delta early.
        if result is not None and not late:
            self._plan_gen += 1
            if self._follower is not None:
                self._follower.cancel()
                self._follower = None
            if result.u_pred is not None:
                self._follower = self._spawn(self._follow_plan(result.u_pred, now_us), "plan")
                if cfg.servo.prepare_next_solve and result.x_pred is not None:
                    self._prepare(result.x_pred[1], now_us)
        if result is not None:
            self._report(now_us, x, result)
        row.update(
            {
                "s1": x[0],
                "s2": x[1],
                "s3": x[2],
                "s4": x[3],
                "vx": x[4],
                "vy": x[5],
                "vz": x[6],
                "u1": float(sent[0]),
                "u2": float(sent[1]),
                "u3": float(sent[2]),
                "u4": float(sent[3]),
                "solve_ms": result.solve_time_s * 1e3 if result else math.nan,
                "status": str(result.status) if result else "busy",
                "iterations": result.iterations if result else "",
                "in_terminal_set": int(result.in_terminal_set) if result else "",
                "fallback": result.fallback if result else "",
                "late": int(late),
                "visibility_slack_px": result.visibility_slack_px if result else "",
                "frame": feat.frame_number,
                "x_pred": ";".join(":".join(f"{v:.5g}" for v in xk) for xk in result.x_pred)
                if result is not None and result.x_pred is not None
                else "",
                "points": ";".join(f"{c:.2f}:{r:.2f}" for c, r in feat.points_px)
                if feat.points_px is not None
                else "",
            }
        )

    def _prepare(self, x_next: np.ndarray, now_us: int) -> None:
        """Queue the preparation of the next tick's solve (:meth:`RobustNMPC.prepare`) in the
        solver's worker, idle until then; a tick that comes early waits behind it (a few
        ms, inside its budget). It never raises; its future only counts the outcome."""
        assert self.nmpc is not None
        loop = asyncio.get_running_loop()
        t_next_s = now_us / 1e6 + self.profile.control.delta_s
        fut = loop.run_in_executor(self._solver_pool, self.nmpc.prepare, x_next, t_next_s)
        fut.add_done_callback(self._count_prepared)

    def _count_prepared(self, fut: asyncio.Future[bool]) -> None:
        if not fut.cancelled() and fut.exception() is None and fut.result():
            self.stats.prepared += 1

    async def _probe_solver(self, now_us: int) -> None:
        """While holding for solver failures, keep solving (without flying the result) so
        that the supervisor sees when the solver recovers."""
        feat, st = self._feature, self.link.state
        if feat is None or feat.s is None or st.velocity_ned is None or st.attitude is None:
            return
        yaw = yaw_of(st.attitude.q)
        x = state_vector(feat.s, self._velocity_ned(), yaw)
        result, _ = await self._solve(x, now_us, self._input_offset(yaw), self._tilt(yaw))
        if result is not None:
            self._solver_failures = self._solver_failures + 1 if result.used_fallback else 0

    async def _solve(
        self, x: np.ndarray, now_us: int, u_offset: np.ndarray, tilt: np.ndarray | None = None
    ) -> tuple[SolveResult | None, bool]:
        """Solve in the worker; (result, late). A solve over the late threshold is late: the
        loop goes on without it (its plan still warms the next solve, so under a starved CPU
        the solves still converge). The NMPC ends every solve within SOLVE_BUDGET of the
        sampling interval (no attempt starts after it, the solvers stop at it), so the
        worker is free when the next tick comes; a tick that finds it still busy flies the
        previous plan and counts a solver failure."""
        assert self.nmpc is not None
        if self._solving is not None and not self._solving.done():
            self.stats.late_solves += 1
            self.stats.busy_ticks += 1
            self._solver_failures += 1
            return None, True
        loop = asyncio.get_running_loop()
        cfg = self.profile
        rate = max(self.link.clock.rate, 1e-3)  # autopilot s per local s
        budget = cfg.servo.late_fraction * cfg.control.delta_s / rate
        limit = SOLVE_BUDGET * cfg.control.delta_s / rate
        fut = loop.run_in_executor(
            self._solver_pool, self.nmpc.solve, x, now_us / 1e6, limit, u_offset, tilt
        )
        self._solving = fut
        try:
            async with asyncio.timeout(max(budget, 0.002)):
                return await asyncio.shield(fut), False
        except TimeoutError:
            self.stats.late_solves += 1
            fut.add_done_callback(self._count_late)
            return None, True

    def _count_late(self, fut: asyncio.Future[SolveResult]) -> None:
        if not fut.cancelled() and fut.exception() is None:
            self.stats.late_solve_ms.append(fut.result().solve_time_s * 1e3)
            self.stats.solve_cpu_ms.append(fut.result().solve_cpu_s * 1e3)

    async def _follow_plan(self, u_pred: np.ndarray, t0_us: int) -> None:
        """Apply the plan's next inputs on time (t0 + k delta, autopilot clock) until a newer
        solve replaces it: the NMPC assumed each input is held for exactly delta, and neither
        a tick that comes late (a slow frame) nor one whose solve is late may stretch it."""
        gen = self._plan_gen
        delta_us = self.profile.control.delta_s * 1e6
        for k in range(1, u_pred.shape[0]):
            while (now := self.link.autopilot_time_us()) is not None and now < t0_us + k * delta_us:
                left_s = (t0_us + k * delta_us - now) / 1e6 / max(self.link.clock.rate, 1e-3)
                await asyncio.sleep(min(max(left_s, 5e-4), 0.01))
            st = self.link.state
            if gen != self._plan_gen or self.supervisor.state not in SERVO_STATES:
                return
            if not self._plan_valid(t0_us + int(k * delta_us)):
                self._hold(t0_us + int(k * delta_us))
                return
            if st.attitude is None or st.velocity_ned is None or self._feature is None:
                return
            yaw = yaw_of(st.attitude.q)
            x = state_vector(self._feature.s, self._velocity_ned(), yaw)
            # The input is made safe to hold for the velocity the lag has still in store, as a
            # tick's is: against the bare velocity a plan flown through busy ticks ran past
            # the bound by what the tilt already held (0.72 m/s, two busy ticks beside two hogs).
            t_k = t0_us + int(k * delta_us)
            settled = self._settled(x, t_k, yaw) if self.profile.servo.predict_latency else x
            u = np.asarray(u_pred[k], dtype=float)
            sent = self._apply_input(t_k, u, yaw, settled[4:7])
            self.link.set_setpoint(self._setpoint(u, sent, x, yaw))

    def _settled(self, x: np.ndarray, now_us: int, yaw: float) -> np.ndarray:
        """``x`` (s, then v m/s in V, from the estimate less its measured error) in the inner
        loops' settled coordinates at ``now_us`` (:func:`companion.servo.predict_settled`): the
        velocity from the last ``servo.velocity_window_s``, brought up to now, plus what the
        attitude and thrust lags still hold."""
        st = self.link.state
        sv = self.profile.servo
        x = np.array(x, dtype=float)
        tpm = thrust_per_mass(self._last_sent)
        # What moves the vehicle is the thrust's acceleration plus the push: in a steady push
        # the vehicle hovers tilted into it, and W = v + tau a of the thrust's alone was
        # -tau d off (0.08 m/s in 0.8 m/s^2), which the NMPC flew as a standing offset.
        a_now = self._thrust_accel_v(now_us, yaw) + rz(yaw).T @ self._push.estimate
        window_us = round(sv.velocity_window_s * 1e6)
        mean = window_mean_velocity(st.velocity_samples, window_us) if window_us else None
        if mean is not None:
            v_mean, back_s = mean
            x[4:] = rz(yaw).T @ (v_mean - self._aid.error) + a_now * back_s
        tau = np.array([sv.attitude_lag_s, sv.attitude_lag_s, sv.thrust_lag_s])
        tau2 = np.array([sv.attitude_lag_t2_s2, sv.attitude_lag_t2_s2, 0.0])
        recent = itertools.islice(reversed(st.attitude_samples), JERK_SAMPLES)
        history = [(a.time_us, a.q) for a in recent][::-1]
        jerk = horizontal_jerk_v(history, yaw, tpm)
        v_age_s = (now_us - (st.velocity_time_us or now_us)) / 1e6
        z = self.profile.desired.height_m
        return predict_settled(x, self._last_u, a_now, tau, 0.0, z, v_age_s, jerk, tau2)

    def _thrust_accel_v(self, now_us: int, yaw: float) -> np.ndarray:
        """(3,) m/s^2, V: the acceleration the thrust gives now, horizontally from the
        attitude (at the collective last sent), vertically from the commands
        (:class:`companion.servo.VerticalLag`)."""
        att = self.link.state.attitude
        assert att is not None
        a = measured_accel_v(att.q, yaw, thrust_per_mass(self._last_sent))
        a[2] = self._vertical.at(now_us)
        return a

    def _observe_push(self, now_us: int, yaw: float) -> None:
        """The push observer's tick (:mod:`companion.estimation.push`). An engagement's first
        seeds it from the attitude the autopilot's hold left, and attitude output's
        disturbance estimate with it: the first attitude sent for u = 0 is then the one the
        vehicle holds (started from none, it levelled the vehicle and a 0.8 m/s^2 push took
        it to 0.68 m/s)."""
        a_ned = rz(yaw) @ self._thrust_accel_v(now_us, yaw)
        if self._push.seed_pending:
            push = self._push.seed(a_ned)
            if self.profile.control.output.mode == "attitude":
                self._disturbance.seed(push)
        self._push.update(now_us, a_ned, self._velocity_ned())

    def _tilt(self, yaw: float) -> np.ndarray:
        """(3,) m/s^2, V: what the vehicle's attitude carries beyond the NMPC's input u (the
        real-image rows tilt the camera by u less it): the disturbance estimate the servo
        sends u less in attitude output; in velocity output the autopilot's loop makes u
        whatever the push, so its attitude carries the whole push."""
        if self.profile.control.output.mode == "velocity":
            return rz(yaw).T @ self._push.estimate
        return self._input_offset(yaw)[:3]

    def _bridged_features(self, feat: FeatureResult, yaw_now: float, now_us: int) -> np.ndarray:
        """The frame's s brought from its capture time to ``now_us`` with the autopilot's
        velocity estimate and yaw (:func:`companion.servo.bridge_features`)."""
        assert feat.s is not None
        try:
            yaw_then = yaw_of(tuple(self.pipeline.history.at(feat.capture_time_us)))
        except AttitudeLookupError:
            yaw_then = yaw_now  # the frame outlived the history: its s as measured
        dp = displacement_ned(self.link.state.velocity_samples, feat.capture_time_us, now_us)
        dp -= self._aid.error * max(now_us - feat.capture_time_us, 0) / 1e6
        return bridge_features(feat.s, dp, yaw_then, yaw_now, self.profile.desired.height_m)

    def _input_offset(self, yaw: float) -> np.ndarray:
        """(4,): the disturbance estimate in V (m/s^2) and no yaw rate: the NMPC's input box
        is shifted by it, and the servo sends the NMPC's input less it."""
        return np.concatenate([rz(yaw).T @ self._disturbance.estimate, [0.0]])

    def _sent(self, u: np.ndarray, yaw: float, v_v: np.ndarray | None = None) -> np.ndarray:
        """What the vehicle is sent for the NMPC's input ``u``: ``u`` less the disturbance
        estimate (the vehicle then moves as the NMPC's model says), saturated to U and, with
        the velocity ``v_v`` (m/s, V) it is sent at, to what is safe to hold
        (:func:`companion.servo.hold_safe_input`)."""
        assert self.nmpc is not None
        sent = np.asarray(u, dtype=float) - self._input_offset(yaw)
        sent = np.clip(sent, -self.nmpc.u_max, self.nmpc.u_max)
        hold_s = self.profile.servo.hold_safe_s
        if hold_s > 0:
            hold_s = starved_hold_s(hold_s, self.profile.control.delta_s, self._gap_s)
        if v_v is not None and hold_s > 0:
            v_max = np.asarray(self.profile.control.bounds.v_max, dtype=float)
            sent = hold_safe_input(sent, v_v, self._input_offset(yaw)[:3], v_max, hold_s)
            sent = np.clip(sent, -self.nmpc.u_max, self.nmpc.u_max)
        return sent

    def _integrate_sent(self, t_us: int) -> None:
        if self._sent_us is not None:
            self._disturbance.commanded(self._sent_h_ned, (t_us - self._sent_us) / 1e6)
        self._sent_us = t_us

    def _observe_disturbance(self, t_us: int, w_ned: np.ndarray) -> None:
        """A tick's settled velocity (m/s, NED) for the disturbance observer."""
        self._integrate_sent(t_us)
        self._disturbance.update(t_us, w_ned)

    def _apply_input(
        self, t_us: int, u: np.ndarray, yaw: float, v_v: np.ndarray | None = None
    ) -> np.ndarray:
        """The NMPC's input ``u`` is commanded from ``t_us`` (autopilot time) on, at velocity
        ``v_v`` (m/s, V; the settled one where known); returns what is sent for it
        (:meth:`_sent`)."""
        self._last_u = np.asarray(u, dtype=float)
        self._note_gap(self.link.autopilot_time_us() or t_us)
        sent = self._sent(self._last_u, yaw, v_v)
        self._last_sent = sent
        self._vertical.command(t_us, float(sent[2]))
        self._integrate_sent(t_us)
        c = self.profile.control
        h_obs = sent[:3]
        if c.output.mode == "velocity" and v_v is not None:
            # A velocity target moves by the NMPC's u (within the bound) and the autopilot's
            # velocity loop, its integrator included, makes that move whatever the wind: what
            # the vehicle does besides is that loop's shortfall. Against the feed-forward sent
            # (u less the estimate) every estimate is a fixed point, and it wound up (PX4 SIH:
            # 1 m/s^2 vertical over 30 s at the image's corner).
            v_max = np.asarray(c.bounds.v_max, dtype=float)
            h_obs = velocity_move(self._last_u[:3], float(u[3]), v_v, c.delta_s, v_max)
        self._sent_h_ned = rz(yaw) @ h_obs
        return sent

    def _note_gap(self, t_us: int) -> None:
        """The gap since the last input applied, as applied (``t_us``, autopilot us: a starved
        follower applies its inputs late), joins the recent worst gap,
        which relaxes back to delta over GAP_MEMORY_S (:func:`companion.servo.starved_hold_s`)."""
        delta = self.profile.control.delta_s
        if self._applied_us is not None:
            dt = max(t_us - self._applied_us, 0) / 1e6
            relaxed = delta + (self._gap_s - delta) * math.exp(-dt / GAP_MEMORY_S)
            self._gap_s = max(dt, relaxed)
            self.stats.input_gap_ms_max = max(self.stats.input_gap_ms_max, dt * 1e3)
        self._applied_us = t_us

    def _setpoint(self, u: np.ndarray, sent: np.ndarray, x: np.ndarray, yaw: float) -> Setpoint:
        """The link setpoint of the NMPC's input ``u``, ``sent`` for it (:meth:`_sent`), in the
        profile's output mode, from ``x`` with the true velocity: the attitude and the
        acceleration feed-forward are ``sent``'s, the velocity target moves by ``u`` (the
        true velocity's change, disturbance included); it is capped at the NMPC's own
        velocity bound and sent in the autopilot's terms (its estimate's measured error
        added back)."""
        c = self.profile.control
        v_max = np.asarray(c.bounds.v_max, dtype=float)
        error_v = rz(yaw).T @ self._aid.error
        return setpoint_for(
            sent, x, yaw, c.output.mode, c.delta_s, c.output.hover_thrust, v_max, error_v, u
        )

    def _plan_valid(self, t_us: int) -> bool:
        """The last plan may still be flown at ``t_us`` (autopilot us): no more than
        ``servo.max_open_loop_s`` past the measurement of the state it was solved from."""
        return t_us - self._plan_measured_us <= self.profile.servo.max_open_loop_s * 1e6

    def _plan_input(self, now_us: int) -> np.ndarray | None:
        """The last plan's input acting now (:func:`plan_step`: the one its follower applied
        last); None when there is none valid (no plan yet, used up, or too old for the
        state: :meth:`_plan_valid`): the caller holds. The local law K (x - xr) is only safe
        near xr, and an input computed from a state that old (a braking law on a starved
        host) flew the vehicle in a growing oscillation at the input bounds."""
        last = self._last_result
        if last is None or last.u_pred is None or not self._plan_valid(now_us):
            return None
        delta_us = self.profile.control.delta_s * 1e6
        k = plan_step(now_us - self._last_result_us, delta_us, last.u_pred.shape[0])
        return None if k is None else np.asarray(last.u_pred[k], dtype=float)

    def _hold_setpoint(self) -> Setpoint:
        """Zero velocity, whatever the output mode: a level attitude would keep the vehicle
        drifting at its last velocity, and PX4 switches loops with the setpoint type. Zero
        on the truth: the autopilot's measured velocity error is added back (a hold in the
        estimate's terms drifted 0.05 m/s up in the SITL's PX4 SIH estimator while priming
        on a loaded host, and 0.7 m/s on PX4's default SIH).

        With the disturbance estimate d as the acceleration feed-forward (-d, NED): PX4
        zeroes its velocity loop's integrator while it flies attitude targets, so the hold
        after an attitude servo starts with none, and a 1 m/s^2 push would carry the vehicle
        at 1/MPC_XY_VEL_P_ACC of it (0.55 m/s) until the integrator caught up. ArduCopter
        integrates a feed-forward into its velocity target (it would accelerate): none."""
        if arducopter(self.link.modes) is not None:
            return hold_velocity(self._aid.error)
        d = self._disturbance.estimate
        return hold_velocity(self._aid.error, tuple(float(-c) for c in d))

    def _hold(self, t_us: int) -> None:
        """The servo holds at ``t_us`` (autopilot us): :meth:`_hold_setpoint`, or level on
        ArduCopter in attitude output. The plan's follower stops, and the disturbance observer
        starts afresh from the next input: meanwhile the autopilot's own loop, not an input
        the observer knows, flies the vehicle."""
        self.stats.holds += 1
        self._plan_gen += 1
        if self._follower is not None and self._follower is not asyncio.current_task():
            self._follower.cancel()
        self._follower = None
        self._last_u = np.zeros(4)
        self._last_sent = np.zeros(4)
        self._vertical.command(t_us, 0.0)
        self._sent_us = None
        self._applied_us = None  # the hold was sent: no input of the servo's held meanwhile
        self._disturbance.restart()
        att = self.link.state.attitude
        copter = arducopter(self.link.modes) is not None
        if copter and self.profile.control.output.mode == "attitude" and att is not None:
            # ArduCopter flies attitude and velocity targets in two modes (GUIDED_NOGPS,
            # GUIDED): a mode switch per starved tick would add its own delays. The attitude
            # that cancels the disturbance estimate (level without one) keeps the velocity,
            # which the inputs sent kept inside its bound (hold_safe_s).
            self.link.set_setpoint(self._still_attitude(yaw_of(att.q)))
        else:
            self.link.set_setpoint(self._hold_setpoint())

    def _still_attitude(self, yaw: float) -> Setpoint:
        """The attitude setpoint of the input 0 (the vehicle sent minus the disturbance
        estimate: it then keeps its velocity in the push) at heading ``yaw`` (rad, NED)."""
        c = self.profile.control
        sent = -self._input_offset(yaw)
        return setpoint_for(sent, np.zeros(7), yaw, "attitude", c.delta_s, c.output.hover_thrust)

    def _report(self, now_us: int, x: np.ndarray, result: SolveResult) -> None:
        """NAMED_VALUE_FLOAT for the GCS at ``servo.status_rate_hz`` of autopilot time."""
        rate = self.profile.servo.status_rate_hz
        if rate <= 0 or now_us - self._last_report_us < 1e6 / rate or self.nmpc is None:
            return
        self._last_report_us = now_us
        e = x - self.nmpc.x_ref
        values = {
            "s1": x[0],
            "s2": x[1],
            "s3": x[2],
            "s4": x[3],
            "xerr_P": math.sqrt(max(float(e @ self.nmpc.design.P @ e), 0.0)),
            "solve_ms": result.solve_time_s * 1e3,
        }
        d = self._disturbance.estimate
        values.update({"dist_n": d[0], "dist_e": d[1], "dist_d": d[2]})
        for name, value in values.items():
            self.link.send_named_value_float(name, float(value))

    def _velocity_ned(self) -> np.ndarray:
        """The autopilot's newest velocity estimate less its measured error (m/s, NED)."""
        assert self.link.state.velocity_ned is not None
        return np.asarray(self.link.state.velocity_ned) - self._aid.error
