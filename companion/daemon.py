"""The companion process: frames and telemetry in, NMPC setpoints out, a supervisor in charge.

Three tasks, all owned and cancelled by :class:`Companion`:
- frames: newest frame -> vision pipeline (in a worker thread) -> latest feature vector;
- control: every delta of *autopilot* time -> supervisor step -> its action (servo: features +
  velocity -> NMPC solve in a worker thread -> setpoint for the link to stream);
- the link's own tasks (heartbeat, setpoint stream, telemetry).
Commands (arm, takeoff, OFFBOARD, hold, land) run as tasks too, so a slow ACK never stalls
the loop, and the supervisor hears back through ``done()`` / ``failed()``.

This module is the lifecycle, the control loop and the supervisor's actions; the frames task
is :class:`companion.frame_feed.FrameFeedMixin`, the servo tick
:class:`companion.servo_tick.ServoMixin` (both inherited by :class:`Companion`), and the run
statistics :mod:`companion.run_stats`.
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
from companion.control.nmpc import RobustNMPC, SolveResult
from companion.desired import desired_features
from companion.estimation.disturbance import DisturbanceObserver
from companion.estimation.push import PushObserver
from companion.estimation.velocity_aid import VelocityAid
from companion.flight_log import FlightLog
from companion.frame_feed import FrameFeedMixin
from companion.link.config import with_instance
from companion.link.errors import CommandRejectedError, LinkError, ProfileMismatchError
from companion.link.factory import make_link
from companion.link.interface import SentSetpoint
from companion.link.modes import FlightMode
from companion.link.setpoints import climb_velocity
from companion.profile import Profile
from companion.rotations import roll_pitch_of, yaw_of
from companion.run_stats import LATENCY_STAGES, Stats
from companion.servo import VerticalLag
from companion.servo_tick import SERVO_STATES, SOLVE_BUDGET, ServoMixin
from companion.supervisor.machine import Action, Observation, State, Supervisor
from companion.vision.frame import FrameSourceError
from companion.vision.pipeline import FeatureResult, VisionPipeline
from companion.vision.sources import make_frame_source
from companion.workers import DaemonExecutor

log = logging.getLogger("companion")
# SERVO_STATES, SOLVE_BUDGET, Stats and LATENCY_STAGES live with the code that uses them, and
# stay importable from here.
__all__ = [
    "LATENCY_STAGES",
    "SERVO_STATES",
    "SOLVE_BUDGET",
    "Companion",
    "Stats",
    "run_companion",
    "transition_statustext",
]

POLL_S = 0.002  # wall-clock poll of the autopilot clock between ticks
EXIT_JOIN_S = 1.0  # wait at exit for a worker's running call (a solve or a detection: ms)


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


class Companion(FrameFeedMixin, ServoMixin):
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
        self._push = PushObserver(sv.disturbance)  # the whole push, either output mode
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
                self._push.reset()
            if self._follower is not None:
                self._follower.cancel()
                self._follower = None
        if new == State.SERVOING and self._servo_mark is None:
            self._servo_mark = (time.monotonic(), time.process_time())
        with contextlib.suppress(Exception):
            self.link.send_statustext(*transition_statustext(new, reason))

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
        if action != Action.SERVO:
            # The autopilot flies the supervisor's setpoint meanwhile, not the servo's last
            # input: the gap to the servo's next input is no starved gap (_note_gap).
            self._applied_us = None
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
        row["push_n"], row["push_e"], row["push_d"] = self._push.estimate.tolist()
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
