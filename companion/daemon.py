"""The companion process: frames and telemetry in, NMPC setpoints out, a supervisor in charge.

Three tasks, all owned and cancelled by :class:`Companion`:
- frames: newest frame -> vision pipeline (in a worker thread) -> latest feature vector;
- control: every delta of *autopilot* time -> supervisor step -> its action (servo: features +
  velocity -> NMPC solve in a worker thread -> setpoint for the link to stream);
- the link's own tasks (heartbeat, setpoint stream, telemetry).
Commands (arm, takeoff, OFFBOARD, hold, land) run as tasks too, so a slow ACK never stalls
the loop, and the supervisor hears back through ``done()`` / ``failed()``.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import itertools
import json
import logging
import math
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.control import design as design_file
from companion.control.model import step_numpy
from companion.control.nmpc import RobustNMPC, SolveResult
from companion.control.setpoints import rz, thrust_per_mass, velocity_move
from companion.desired import desired_features
from companion.estimation.disturbance import DisturbanceObserver
from companion.estimation.velocity_aid import VelocityAid
from companion.flight_log import FlightLog
from companion.link.config import with_instance
from companion.link.errors import CommandRejectedError, LinkError, ProfileMismatchError
from companion.link.factory import make_link
from companion.link.interface import SentSetpoint
from companion.link.modes import FlightMode, arducopter
from companion.link.setpoints import Setpoint, climb_velocity, hold_attitude, hold_velocity
from companion.profile import Profile
from companion.rotations import roll_pitch_of, yaw_of
from companion.run_stats import LATENCY_STAGES, Stats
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
from companion.supervisor.machine import Action, Observation, State, Supervisor
from companion.vision.attitude import AttitudeLookupError
from companion.vision.frame import (
    Frame,
    FrameDecodeError,
    FrameSourceError,
    FrameTimeoutError,
    WireFrame,
)
from companion.vision.pipeline import FeatureResult, VisionPipeline
from companion.vision.sources import make_frame_source
from companion.workers import DaemonExecutor

log = logging.getLogger("companion")
SERVO_STATES = (State.SERVOING, State.CONVERGED)
POLL_S = 0.002  # wall-clock poll of the autopilot clock between ticks
EXIT_JOIN_S = 1.0  # wait at exit for a worker's running call (a solve or a detection: ms)
JERK_SAMPLES = 16  # attitude samples searched for the jerk baseline (>= 20 ms at 100 Hz)
UNDECODABLE = "undecodable"  # frames-rejected key of a frame that was not a JPEG
ATTITUDE_WAIT_S = 0.05  # a frame waits this long (local s) for the attitude of its time
GAP_MEMORY_S = 2.0  # autopilot s over which a late input's gap is forgotten (20 ticks)
SOLVE_BUDGET = 0.9  # of delta (wall time at the autopilot clock's rate): a solve's hard limit


def _offset_port(uri: str, n: int) -> str:
    """``udp://host:port[?q]`` with the port + n (a SITL instance's video stream)."""
    head, sep, query = uri.partition("?")
    base, _, port = head.rpartition(":")
    return f"{base}:{int(port) + n}{sep}{query}" if port.isdigit() else uri


def _not_yet(exc: BaseException) -> bool:
    """An arm refused by the autopilot's pre-arm checks, which pass later (PX4:
    TEMPORARILY_REJECTED; ArduCopter: FAILED; DENIED by either while a check fails)."""
    return isinstance(exc, CommandRejectedError) and exc.result in (
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
        mavlink.MAV_RESULT_DENIED,
        mavlink.MAV_RESULT_FAILED,
    )


WARNING_STATES = (
    State.TARGET_LOST,
    State.LINK_LOST,
    State.PILOT_TOOK_OVER,
    State.ABORTING,
    State.SOLVER_HOLD,
)


def transition_statustext(new: State, reason: str) -> tuple[int, str]:
    """(MAV_SEVERITY, text) the GCS is told when the supervisor enters ``new``: the whole
    reason, which the link sends in 50-byte chunks when it is longer."""
    warn = new in WARNING_STATES
    severity = mavlink.MAV_SEVERITY_WARNING if warn else mavlink.MAV_SEVERITY_INFO
    return severity, f"IBVS: {reason}"


class Companion:
    """One run of the companion against one vehicle."""

    def __init__(self, profile: Profile, instance: int = 0, log_dir: Path | None = None) -> None:
        self.profile = profile
        self.instance = instance
        self.log_dir = log_dir
        link_cfg = with_instance(profile.link, instance)
        if log_dir is not None:
            link_cfg = dataclasses.replace(link_cfg, tlog_path=str(log_dir / "companion.tlog"))
        self.link = make_link(link_cfg, hover_thrust=profile.control.output.hover_thrust)
        vision = profile.vision
        if instance and vision.source.kind == "sitl_udp":
            src = dataclasses.replace(vision.source, port=vision.source.port + instance)
            vision = dataclasses.replace(vision, source=src)
        elif instance and (vision.source.uri or "").startswith("udp://"):
            src = dataclasses.replace(vision.source, uri=_offset_port(vision.source.uri, instance))
            vision = dataclasses.replace(vision, source=src)
        self.vision_cfg = vision
        self.pipeline = VisionPipeline(profile.camera, profile.target, vision, profile.desired)
        self.link.add_attitude_sink(self.pipeline.history)
        self.supervisor = Supervisor(profile.supervisor)
        self.supervisor.on_transition = self._on_transition
        self.stats = Stats()
        self.nmpc: RobustNMPC | None = None
        self._vision_pool = DaemonExecutor("vision")
        self._solver_pool = DaemonExecutor("nmpc")
        self._feature: FeatureResult | None = None
        self._new_feature = False
        self._feature_event = asyncio.Event()
        self._last_frame_number: int | None = None
        self._last_u = np.zeros(4)  # the NMPC's input acting now
        self._last_sent = np.zeros(4)  # what was sent for it
        sv = profile.servo
        self._vertical = VerticalLag(sv.thrust_lag_s, sv.actuation_delay_s)
        self._aid = VelocityAid(sv.velocity_aid, profile.desired.height_m)
        self._disturbance = DisturbanceObserver(sv.disturbance)
        self._sent_h_ned = np.zeros(3)  # the acceleration last sent (m/s^2, NED), since
        self._sent_us: int | None = None
        self._applied_us: int | None = None  # when the servo's last input was applied
        self._gap_s = profile.control.delta_s  # recent worst gap between inputs (autopilot s)
        self._last_result: SolveResult | None = None
        self._solving: asyncio.Future[SolveResult] | None = None
        self._last_result_us = 0
        self._plan_measured_us = 0  # when the state the last plan was solved from was measured
        self._plan_gen = 0
        self._follower: asyncio.Task[None] | None = None
        self._solver_failures = 0
        self._stop = False
        self._stop_event = asyncio.Event()
        self._connected = False
        self._engaged = profile.supervisor.auto  # a GCS start/stop command changes it
        self._tasks: set[asyncio.Task[Any]] = set()
        # Autopilot times (us) of the newest features: received, features ready; and of the
        # tick whose setpoint is being sent: capture, received, features, tick, solved (None
        # when no new frame's setpoint is pending).
        self._feature_marks: tuple[int | None, int | None] = (None, None)
        self._pending_marks: tuple[int | None, ...] | None = None
        self._tick_on_frame = False  # the running tick was triggered by a new frame
        self._last_solved_frame = -1
        self._last_report_us = -(10**12)
        self._started = (time.monotonic(), time.process_time())
        self._servo_mark: tuple[float, float] | None = None  # wall, CPU at the servo's start
        self.flight_log = FlightLog(log_dir / "flight.csv") if log_dir is not None else None

    # ------------------------------------------------------------------ lifecycle
    async def run(self) -> int:
        """Run until the supervisor is done; returns the process exit code."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.request_stop)
        try:
            log.info("building the NMPC (%s)", self.profile.control.solver.method)
            self.nmpc = await loop.run_in_executor(self._solver_pool, self._build_nmpc)
            log.info("NMPC ready (compiled: %s)", self.nmpc.compiled)
            # Encoded frames are decoded in the vision worker, with their detection.
            source = make_frame_source(
                self.vision_cfg, self.profile.camera, self._clock_us, decode=False
            )
            if not await self._connect_unless_stopped():
                return 0  # never connected: nothing to hand back
            self.link.add_setpoint_listener(self._on_setpoint_sent)
            if not self.link.set_command_handler(self._on_command):
                log.info("this link backend cannot receive GCS commands (start/stop)")
            async with source:
                frames = self._spawn(self._frames(source), "frames")
                try:
                    return await self._control()
                finally:
                    # Before the source closes: a source closed under its reader ends it,
                    # which is no failure at shutdown.
                    frames.cancel()
                    await asyncio.gather(frames, return_exceptions=True)
        finally:
            for task in self._tasks:
                task.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            await self.link.close()
            for pool in (self._vision_pool, self._solver_pool):
                pool.shutdown(wait=False, cancel_futures=True)
            # The last detection or solve may still be running: one left in native code when
            # the interpreter finalizes aborts the process (exit -6 after a clean flight; seen
            # in 1 of 6 MPEG-TS flights). Bounded, so a stuck solver cannot hold up the exit.
            for pool in (self._vision_pool, self._solver_pool):
                if not await asyncio.to_thread(pool.join, EXIT_JOIN_S):
                    log.warning("%s worker still busy at exit", pool.name)
            if self.flight_log is not None:
                self.flight_log.close()

    def _on_command(self, command: int, params: tuple[float, ...]) -> int:
        """MAV_CMD_USER_1 to the companion's component: param1 1 starts servoing (a flying
        vehicle is taken over even without supervisor.auto), 0 stops (hold, hand back, wait)."""
        if command != mavlink.MAV_CMD_USER_1:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if params[0] not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED
        self._engaged = params[0] == 1.0
        log.info("GCS: %s servoing", "start" if self._engaged else "stop")
        return mavlink.MAV_RESULT_ACCEPTED

    def request_stop(self) -> None:
        if self._connected:
            log.info("stop requested: holding and handing back")
        else:
            log.info("stop requested before the link connected: exiting")
        self._stop = True
        self._stop_event.set()

    async def _connect_unless_stopped(self) -> bool:
        """Connect the link; False when a stop request comes first (the connect is cancelled:
        the vehicle was never commanded, so there is nothing to hand back)."""
        if self._stop:
            return False
        connect = asyncio.ensure_future(self.link.connect())
        stop = asyncio.ensure_future(self._stop_event.wait())
        try:
            await asyncio.wait((connect, stop), return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (connect, stop):
                if not task.done():
                    task.cancel()
            await asyncio.gather(connect, stop, return_exceptions=True)
        if connect.cancelled():
            return False
        connect.result()  # the link's error, if it failed
        self._connected = True
        return True

    def _build_nmpc(self) -> RobustNMPC:
        p = self.profile
        d = design_file.load(p.control.design_file, p.control, p.desired.height_m)
        x_ref = np.concatenate([desired_features(p.desired), np.zeros(3)])
        return RobustNMPC(p.control, d, p.desired.height_m, p.desired.yaw_rad, x_ref=x_ref)

    def _spawn(self, coro: Any, name: str) -> asyncio.Task[Any]:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def _clock_us(self) -> int:
        now = self.link.autopilot_time_us()
        return int(now) if now is not None else 0

    def _on_transition(self, old: State, new: State, reason: str) -> None:
        if new in (State.PRIMING, State.TARGET_LOST, State.SOLVER_HOLD, State.LINK_LOST):
            # The servo pauses: a stale warm start or plan would be worse than a cold start.
            # The reset is queued on the solver's thread, after any solve still running.
            if self.nmpc is not None:
                self._solver_pool.submit(self.nmpc.reset)
            self._last_result = None
            self._last_u = np.zeros(4)
            self._last_sent = np.zeros(4)
            self._vertical.reset()
            if new == State.PRIMING:
                self._aid.reset()  # a new engagement: the error is measured afresh
                self._disturbance.reset()
            if self._follower is not None:
                self._follower.cancel()
                self._follower = None
        if new == State.SERVOING and self._servo_mark is None:
            self._servo_mark = (time.monotonic(), time.process_time())
        with contextlib.suppress(Exception):
            self.link.send_statustext(*transition_statustext(new, reason))

    # ------------------------------------------------------------------ frames
    async def _frames(self, source: Any) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                frame = await anext(source)
            except FrameTimeoutError:
                continue  # no frame for a while: the supervisor sees the age grow
            except StopAsyncIteration:
                log.warning("frame source ended: no more frames")
                return
            except FrameSourceError as exc:
                log.error("frame source ended: %s", exc)
                return
            received_us = self.link.autopilot_time_us()
            st = self.stats
            st.frames += 1
            if self._last_frame_number is not None and frame.number > self._last_frame_number + 1:
                st.frames_dropped += frame.number - self._last_frame_number - 1
            self._last_frame_number = frame.number
            await self._attitude_at(frame.capture_time_us)
            try:
                result = await loop.run_in_executor(self._vision_pool, self._features, frame)
            except FrameDecodeError as exc:
                log.warning("%s", exc)
                st.rejected[UNDECODABLE] = st.rejected.get(UNDECODABLE, 0) + 1
                continue
            except FrameSourceError as exc:
                log.error("frame source ended: %s", exc)
                return
            if result.ok:
                st.frames_valid += 1
                self._aid_update(result)
                self._feature = result
                self._feature_marks = (received_us, self.link.autopilot_time_us())
                self._new_feature = True
                self._feature_event.set()
            else:
                key = str(result.reason)
                st.rejected[key] = st.rejected.get(key, 0) + 1

    async def _attitude_at(self, t_us: int) -> None:
        """Wait until the attitude telemetry reaches ``t_us``, while the autopilot's clock is
        less than ATTITUDE_WAIT_S past it (and as long in local time): a camera that delivers a
        frame before the autopilot's attitude of its capture time (a follower camera on the
        simulator's truth, about 5 % of PX4 SIH's frames) would otherwise have it rejected as
        newer than every attitude; an attitude stream that lags for good (MAVSDK's queues on a
        busy host) is not waited for."""
        wait_us = ATTITUDE_WAIT_S * 1e6
        end = time.monotonic() + ATTITUDE_WAIT_S
        while (att := self.link.state.attitude) is None or att.time_us < t_us:
            now = self.link.autopilot_time_us()
            if time.monotonic() >= end or now is None or now >= t_us + wait_us:
                return  # the pipeline decides: held briefly, or rejected as too new
            await asyncio.sleep(0.002)

    def _aid_update(self, feat: FeatureResult) -> None:
        """The frame's moments against the autopilot's velocity (:class:`VelocityAid`)."""
        assert feat.s is not None
        try:
            yaw = yaw_of(tuple(self.pipeline.history.at(feat.capture_time_us)))
        except AttitudeLookupError:
            return
        self._aid.update(feat.capture_time_us, feat.s, yaw, self.link.state.velocity_samples)

    def _velocity_ned(self) -> np.ndarray:
        """The autopilot's newest velocity estimate less its measured error (m/s, NED)."""
        assert self.link.state.velocity_ned is not None
        return np.asarray(self.link.state.velocity_ned) - self._aid.error

    def _features(self, frame: Frame | WireFrame) -> FeatureResult:
        """Decode (if the source did not) and process one frame: in the vision worker."""
        return self.pipeline.process(frame.decoded())

    # ------------------------------------------------------------------ control
    async def _control(self) -> int:
        """Tick on each new valid frame (at most once per 0.75 delta), and at the latest
        1.2 delta after the previous tick, in autopilot time: the frame that is solved on is
        then only milliseconds old, yet the loop never waits long when no frame comes."""
        delta_us = int(self.profile.control.delta_s * 1e6)
        last_tick: int | None = None
        while True:
            now = self.link.autopilot_time_us()
            if now is None:
                await asyncio.sleep(POLL_S)
                if self._stop:
                    return 0
                continue
            self._feature_event.clear()  # before reading the flag: a later frame re-sets it
            fresh = self._new_feature and (last_tick is None or now - last_tick >= 0.75 * delta_us)
            due = last_tick is None or now - last_tick >= 1.2 * delta_us
            if not (fresh or due or not self.link.healthy()):
                # Sleep until a frame's features arrive or the deadline, whichever is first.
                left_s = (last_tick + 1.2 * delta_us - now) / 1e6 / max(self.link.clock.rate, 1e-3)
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(min(max(left_s, 1e-3), 0.02)):
                        await self._feature_event.wait()
                continue
            self._new_feature = False
            last_tick = now
            self._tick_on_frame = fresh
            action = await self._tick(now)
            if action == Action.EXIT:
                self._finish()
                return self.supervisor.exit_code
            if not self.link.healthy():
                await asyncio.sleep(0.05)  # telemetry is stale: tick on the wall clock

    def _converging(self) -> bool:
        """The pose is reached: the last solve's state has every image moment within
        ``servo.converged_tolerance`` of the reference and every velocity within
        ``servo.converged_velocity_m_s`` (not only x inside Omega(eps), which a profile
        without the terminal set or the dual mode does not use), and the disturbance
        estimate is settled."""
        res = self._last_result
        if res is None or res.x_pred is None or self.nmpc is None:
            return False
        sv = self.profile.servo
        off = np.abs(res.x_pred[0] - self.nmpc.x_ref)
        return bool(
            off[:4].max() <= sv.converged_tolerance
            and off[4:].max() <= sv.converged_velocity_m_s
            and self._disturbance.settled
        )

    def _observation(self, now_us: int) -> Observation:
        st = self.link.state
        feat = self._feature
        age = None if feat is None else (now_us - feat.capture_time_us) / 1e6
        at_pose = self._converging()
        return Observation(
            t_us=now_us,
            link_healthy=self.link.healthy(),
            armed=st.armed,
            in_air=st.in_air,
            mode=st.mode,
            engaged=self._engaged,
            feature_age_s=age,
            at_pose=at_pose,
            solver_failures=self._solver_failures,
            stop_requested=self._stop,
            height_m=None if st.position_ned is None else -st.position_ned[2],
        )

    async def _tick(self, now_us: int) -> Action:
        obs = self._observation(now_us)
        action = self.supervisor.step(obs)
        row: dict[str, Any] = {"t": now_us / 1e6, "action": str(action)}
        if action == Action.SERVO:
            await self._servo(now_us, row)
        elif action in (Action.STREAM_HOLD, Action.START_OFFBOARD):
            self._last_result = None if action == Action.START_OFFBOARD else self._last_result
            self.link.set_setpoint(self._hold_setpoint())
            if self.supervisor.state == State.SOLVER_HOLD:
                await self._probe_solver(now_us)
            if action == Action.START_OFFBOARD:
                self._command(self.link.start_offboard(), "start offboard")
        elif action == Action.SEARCH:
            self.link.set_setpoint(climb_velocity(self.profile.supervisor.search_climb_m_s))
        elif action == Action.STOP_STREAMING:
            self.link.stop_streaming()
        elif action == Action.ARM:
            self._command(self.link.arm(), "arm")
        elif action == Action.TAKEOFF:
            self._command(self.link.takeoff(self.profile.supervisor.takeoff_altitude_m), "takeoff")
        elif action in (Action.HAND_BACK, Action.LAND):
            self.link.set_setpoint(self._hold_setpoint())
            self._command(self._hand_back(action == Action.LAND), str(action))
        self._log_row(row, obs)
        return action

    def _command(self, coro: Any, what: str) -> None:
        async def run() -> None:
            try:
                await coro
            except (LinkError, TimeoutError) as exc:
                t = self.link.autopilot_time_us() or 0
                if self.supervisor.state == State.ARMING and _not_yet(exc):
                    self.supervisor.refused(t, f"{what} refused: {exc}")
                    return
                log.error("%s failed: %s", what, exc)
                if self.supervisor.state in (State.ARMING, State.TAKING_OFF):
                    self.supervisor.failed(t, f"{what} failed: {exc}")
                elif self.supervisor.state == State.PRIMING:
                    self.supervisor.retry()  # ask for OFFBOARD again on the next tick
                else:
                    self.supervisor.done()
                return
            self.supervisor.done()

        self._spawn(run(), what)

    async def _hand_back(self, land: bool) -> None:
        was = self.link.state.mode
        try:
            found = await self.link.hand_back(land)
        finally:
            self.link.stop_streaming()
        # Only a vehicle believed in OFFBOARD was taken; one still priming never was ours.
        if found is not None and was is FlightMode.OFFBOARD:
            self.supervisor.left_offboard(self.link.autopilot_time_us() or 0, found)

    def _hold_setpoint(self) -> Setpoint:
        """Zero velocity, whatever the output mode: a level attitude would keep the vehicle
        drifting at its last velocity, and PX4 switches loops with the setpoint type. Zero
        on the truth: the autopilot's measured velocity error is added back (a hold in the
        estimate's terms drifted 0.05 m/s up in the SITL's PX4 SIH estimator while priming
        on a loaded host, and 0.7 m/s on PX4's default SIH)."""
        return hold_velocity(self._aid.error)

    async def _servo(self, now_us: int, row: dict[str, Any]) -> None:
        feat = self._feature
        st = self.link.state
        assert feat is not None and feat.s is not None and self.nmpc is not None
        if st.velocity_ned is None or st.attitude is None:
            self.link.set_setpoint(self._hold_setpoint())
            return
        yaw = yaw_of(st.attitude.q)
        error = self._aid.error
        x_measured = state_vector(feat.s, self._velocity_ned(), yaw)
        x = x_measured.copy()
        cfg = self.profile
        if cfg.servo.predict_latency:
            z = cfg.desired.height_m
            x[:4] = self._bridged_features(feat, yaw, now_us)
            sv = cfg.servo
            tpm = thrust_per_mass(self._last_sent)
            a_now = measured_accel_v(st.attitude.q, yaw, tpm)
            a_now[2] = self._vertical.at(now_us)
            window_us = round(sv.velocity_window_s * 1e6)
            mean = window_mean_velocity(st.velocity_samples, window_us) if window_us else None
            if mean is not None:
                v_mean, back_s = mean
                x[4:] = rz(yaw).T @ (v_mean - error) + a_now * back_s
            tau = np.array([sv.attitude_lag_s, sv.attitude_lag_s, sv.thrust_lag_s])
            tau2 = np.array([sv.attitude_lag_t2_s2, sv.attitude_lag_t2_s2, 0.0])
            recent = itertools.islice(reversed(st.attitude_samples), JERK_SAMPLES)
            history = [(a.time_us, a.q) for a in recent][::-1]
            jerk = horizontal_jerk_v(history, yaw, tpm)
            v_age_s = (now_us - (st.velocity_time_us or now_us)) / 1e6
            x = predict_settled(x, self._last_u, a_now, tau, 0.0, z, v_age_s, jerk, tau2)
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
            result, late = await self._solve(x, now_us, self._input_offset(yaw))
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
        result, _ = await self._solve(x, now_us, self._input_offset(yaw))
        if result is not None:
            self._solver_failures = self._solver_failures + 1 if result.used_fallback else 0

    async def _solve(
        self, x: np.ndarray, now_us: int, u_offset: np.ndarray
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
            self._solver_pool, self.nmpc.solve, x, now_us / 1e6, limit, u_offset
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
            u = np.asarray(u_pred[k], dtype=float)
            sent = self._apply_input(t0_us + int(k * delta_us), u, yaw, x[4:7])
            self.link.set_setpoint(self._setpoint(u, sent, x, yaw))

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
            # GUIDED): a mode switch per starved tick would add its own delays. Level keeps
            # the velocity, which the inputs sent kept inside its bound (hold_safe_s).
            hover = self.profile.control.output.hover_thrust
            self.link.set_setpoint(hold_attitude(yaw_of(att.q), hover))
        else:
            self.link.set_setpoint(self._hold_setpoint())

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

    def _on_setpoint_sent(self, sent: SentSetpoint) -> None:
        if self._pending_marks is not None and sent.autopilot_us is not None:
            marks = (*self._pending_marks, sent.autopilot_us)
            self._pending_marks = None
            capture_us = marks[0]
            assert capture_us is not None  # a frame's own stamp
            self.stats.latency_ms.append((sent.autopilot_us - capture_us) / 1e3)
            if None not in marks:
                for name, (a, b) in zip(LATENCY_STAGES, itertools.pairwise(marks), strict=True):
                    self.stats.stage_ms[name].append((b - a) / 1e3)

    def _log_row(self, row: dict[str, Any], obs: Observation) -> None:
        if self.flight_log is None:
            return
        row["state"] = str(self.supervisor.state)
        row["feature_age_s"] = obs.feature_age_s if obs.feature_age_s is not None else math.nan
        att = self.link.state.attitude
        if att is not None:
            row["roll"], row["pitch"] = roll_pitch_of(att.q)
            row["yaw"] = yaw_of(att.q)
        pos = self.link.state.position_ned
        if pos is not None:
            row["x"], row["y"], row["z"] = pos
        row["frames_received"] = self.stats.frames
        row["frames_valid"] = self.stats.frames_valid
        row["verr_n"], row["verr_e"], row["verr_d"] = self._aid.error.tolist()
        row["dist_n"], row["dist_e"], row["dist_d"] = self._disturbance.estimate.tolist()
        self.flight_log.write(row)

    def _finish(self) -> None:
        summary = {
            "event": "companion_done",
            "state": str(self.supervisor.state),
            "reason": self.supervisor.reason,
            "exit_code": self.supervisor.exit_code,
            "transitions": [
                {"t": round(t / 1e6, 3), "to": str(new), "why": why}
                for t, _, new, why in self.supervisor.transitions
            ],
        }
        summary.update(self.stats.summary())
        wall, cpu = time.monotonic() - self._started[0], time.process_time() - self._started[1]
        summary.update({"wall_s": round(wall, 3), "cpu_s": round(cpu, 3)})
        if self._servo_mark is not None:
            sw = time.monotonic() - self._servo_mark[0]
            sc = time.process_time() - self._servo_mark[1]
            summary["servo_cpu_share"] = round(sc / sw, 4) if sw > 0 else None
        print(json.dumps(summary), flush=True)
        if self.log_dir is not None:
            # The file also keeps every frame's latency (benchmarks pool them over flights).
            samples = [round(v, 3) for v in self.stats.latency_ms]
            stages = {k: [round(v, 3) for v in vs] for k, vs in self.stats.stage_ms.items()}
            full = summary | {"latency_ms_samples": samples, "latency_stage_samples": stages}
            (self.log_dir / "companion_summary.json").write_text(json.dumps(full, indent=1))


async def run_companion(profile: Profile, instance: int, log_dir: Path | None) -> int:
    """Build and run the companion; its own errors end with a message and exit code 1 (2 when
    the vehicle found does not fit the profile)."""
    start = time.monotonic()
    companion = Companion(profile, instance, log_dir)
    try:
        return await companion.run()
    except ProfileMismatchError as exc:
        log.error("profile: %s", exc)
        return 2
    except LinkError as exc:
        log.error("link: %s", exc)
        return 1
    except FrameSourceError as exc:
        log.error("camera: %s", exc)
        return 1
    finally:
        log.info("companion ran %.1f s", time.monotonic() - start)
