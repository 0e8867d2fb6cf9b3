"""The flight of ``companion calibrate-lag``: the async shell that flies the schedule of
:mod:`companion.lag_plan` through the profile's link and records what it needs to fit.

It owns nothing but the link (whose tasks the link owns and ``close`` cancels). What it
records, all on the autopilot's clock (us): every attitude sample (ATTITUDE /
ATTITUDE_QUATERNION ``time_boot_ms``), every velocity sample (LOCAL_POSITION_NED), and every
setpoint the link sent, with its send time as the companion's clock estimate stamps it (the
same clock the servo plans on) and the schedule segment it belongs to.

Safety, checked every tick (TICK_S of autopilot time) while OFFBOARD is ours: the vehicle
leaving OFFBOARD (a pilot or GCS) stops the setpoints at once and never takes it back; stale
telemetry stops them too (the autopilot's offboard-loss failsafe holds, as with the daemon);
a tilt, distance or speed beyond :func:`companion.lag_plan.limits_for`, or SIGINT/SIGTERM,
hands the vehicle back (hold, then stop streaming). A setpoint is streamed the whole time
OFFBOARD is active.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.lag_plan import (
    THRUST_DOUBLETS,
    Segment,
    altitude_correction,
    attitude_thrust,
    limits_for,
    outside_limits,
    recentre_velocity,
    recentred,
    schedule,
    start_action,
)
from companion.link.config import with_instance
from companion.link.errors import LinkError
from companion.link.factory import make_link
from companion.link.interface import SentSetpoint, VehicleLink
from companion.link.modes import FlightMode
from companion.link.setpoints import AttitudeSetpoint, Setpoint, VelocitySetpoint, hold_velocity
from companion.rotations import quat_from_euler, roll_pitch_of, yaw_of

log = logging.getLogger("companion.calibrate_lag")

TICK_S = 0.02  # autopilot s between setpoint updates and safety checks
HOLD_S = 1.0  # each tilt / level / thrust segment (autopilot s)
THRUST_FRACTION = 0.08  # thrust step, fraction of the hover thrust (0.8 m/s^2 on the SITL)
TAKEOFF_NEAR_M = 0.3  # the takeoff is done within this of its height


class AbortError(Exception):
    """The calibration stops: ``message`` for the operator; ``hand_back`` whether the vehicle
    is still ours to hand back (False: someone else has it, or the link is gone)."""

    def __init__(self, message: str, hand_back: bool) -> None:
        super().__init__(message)
        self.hand_back = hand_back


@dataclass
class Recording:
    """What the flight recorded (see the module docstring); times are autopilot us.

    ``attitude``: (t, roll, pitch) rad; ``velocity``: (t, v NED m/s); ``sent``: (t,
    segment index) of every setpoint sent while the schedule ran; ``segments``: the schedule.
    """

    segments: list[Segment]
    hover_thrust: float
    attitude: list[tuple[int, float, float]] = field(default_factory=list)
    velocity: list[tuple[int, tuple[float, float, float]]] = field(default_factory=list)
    sent: list[tuple[int, int]] = field(default_factory=list)

    def segment_starts_us(self) -> list[int | None]:
        """When each segment's first setpoint left (autopilot us; None if it never did)."""
        starts: list[int | None] = [None] * len(self.segments)
        for t_us, seg in self.sent:
            if starts[seg] is None:
                starts[seg] = t_us
        return starts


class Recorder:
    """Attitude sink and setpoint listener of the link, filling a :class:`Recording`."""

    def __init__(self, rec: Recording) -> None:
        self.rec = rec
        # id -> (setpoint, segment): the setpoint is kept so its id is never reused.
        self._segment_of: dict[int, tuple[Setpoint, int]] = {}

    def append(self, time_us: int, q: tuple[float, float, float, float]) -> None:
        roll, pitch = roll_pitch_of(q)
        self.rec.attitude.append((int(time_us), roll, pitch))

    def tag(self, sp: Setpoint, segment: int) -> Setpoint:
        self._segment_of[id(sp)] = (sp, segment)
        return sp

    def on_sent(self, sent: SentSetpoint) -> None:
        entry = self._segment_of.get(id(sent.setpoint))
        if entry is not None and sent.autopilot_us is not None:
            self.rec.sent.append((int(sent.autopilot_us), entry[1]))

    def poll_velocity(self, samples: Any) -> None:
        """Copy the velocity samples newer than the last one kept (the link's deque holds
        only a few seconds, so this runs every tick)."""
        last = self.rec.velocity[-1][0] if self.rec.velocity else -1
        self.rec.velocity.extend((int(t), v) for t, v in list(samples) if t > last)


class LagFlight:
    """One calibration flight against one vehicle (see the module docstring)."""

    def __init__(
        self,
        profile: Any,
        instance: int,
        tilt_rad: float,
        steps: int,
        log_dir: Path | None = None,
        doublets: int = THRUST_DOUBLETS,
    ) -> None:
        self.profile = profile
        cfg = with_instance(profile.link, instance)
        if log_dir is not None:
            cfg = dataclasses.replace(cfg, tlog_path=str(log_dir / "companion.tlog"))
        self.hover = profile.control.output.hover_thrust
        self.link: VehicleLink = make_link(cfg, hover_thrust=self.hover)
        self.tilt_rad = tilt_rad
        self.rec = Recording(
            schedule(tilt_rad, steps, HOLD_S, THRUST_FRACTION, doublets), self.hover
        )
        self.recorder = Recorder(self.rec)
        self.limits = limits_for(tilt_rad, HOLD_S)
        self.handed_back: bool | None = None  # None: OFFBOARD was never ours
        self.notes: list[str] = []
        self._stop = False
        self._offboard = False
        self._yaw = 0.0
        self._start: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._correction = 0.0

    def request_stop(self) -> None:
        log.warning("stop requested: handing the vehicle back")
        self._stop = True

    # ------------------------------------------------------------------ the run
    async def run(self) -> Recording:
        """Connect, take the vehicle, fly the schedule, hand back; the recording.

        Raises :class:`AbortError` (after handing back when it still could) or
        :class:`~companion.link.errors.LinkError` with a message for the operator."""
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, self.request_stop)
        link = self.link
        try:
            await link.connect()
            try:
                await link.wait_healthy(self.profile.link.connect_timeout_s)
            except LinkError as exc:
                raise AbortError(f"no telemetry: {exc}", hand_back=False) from None
            link.add_attitude_sink(self.recorder)
            link.add_setpoint_listener(self.recorder.on_sent)
            await self._ensure_flying()
            await self._take_offboard()
            try:
                for i, seg in enumerate(self.rec.segments):
                    await self._fly(i, seg)
            except AbortError as exc:
                if exc.hand_back:
                    await self._hand_back()
                raise
            except LinkError as exc:
                await self._hand_back()
                raise AbortError(f"link failed during the calibration: {exc}", False) from None
            await self._hand_back()
            if not self.handed_back:
                raise AbortError("the hold after the calibration was refused", hand_back=False)
            return self.rec
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.remove_signal_handler(sig)
            await link.close()

    def _now_us(self) -> int:
        now = self.link.autopilot_time_us()
        if now is None:
            raise AbortError("the autopilot clock is unknown (no timestamped telemetry)", False)
        return now

    async def _wait(self, done: Any, timeout_s: float, what: str) -> None:
        """Until ``done()`` on the autopilot clock, checking the link and SIGINT;
        AbortError naming ``what`` after ``timeout_s`` autopilot s."""
        t0 = self._now_us()
        while not done():
            if self._stop:
                raise AbortError(f"interrupted while waiting for {what}", hand_back=False)
            if not self.link.healthy():
                raise AbortError(f"telemetry lost while waiting for {what}", hand_back=False)
            if self._now_us() - t0 > timeout_s * 1e6:
                raise AbortError(f"{what} did not happen within {timeout_s:g} s", hand_back=False)
            await self.link.sleep_autopilot(TICK_S)

    async def _ensure_flying(self) -> None:
        """Take off to the profile's search height if it may (supervisor.auto) and must."""
        if self._stop:
            raise AbortError("interrupted before anything was commanded", hand_back=False)
        st, sup = self.link.state, self.profile.supervisor
        action = start_action(sup.auto, st.armed, st.in_air)
        if action == "fly":
            return
        if action != "take_off":
            raise AbortError(action, hand_back=False)
        ground = st.position_ned
        if ground is None:
            raise AbortError("no position estimate: cannot judge the takeoff height", False)
        alt = sup.takeoff_altitude_m
        log.info("landed and supervisor.auto is true: arming and taking off to %g m", alt)
        try:
            await self.link.arm()
            await self.link.takeoff(alt)
        except LinkError as exc:
            raise AbortError(f"arm/takeoff failed: {exc}", hand_back=False) from None

        def up() -> bool:
            p = self.link.state.position_ned
            high = p is not None and ground[2] - p[2] >= alt - TAKEOFF_NEAR_M
            return high and self.link.state.in_air and self.link.state.mode is FlightMode.HOLD

        await self._wait(up, sup.step_timeout_s, f"the takeoff to {alt:g} m")

    def _level(self, thrust: float) -> AttitudeSetpoint:
        return AttitudeSetpoint(quat_from_euler(0.0, 0.0, self._yaw), 0.0, thrust)

    async def _take_offboard(self) -> None:
        """Stream level attitude at the hover thrust for ``supervisor.prime_s``, then OFFBOARD."""
        st = self.link.state
        if st.attitude is None or st.position_ned is None:
            raise AbortError("no attitude or position telemetry", hand_back=False)
        self._yaw = yaw_of(st.attitude.q)
        self.link.set_setpoint(self._level(self.hover))
        await self.link.sleep_autopilot(self.profile.supervisor.prime_s)
        if self._stop:
            self.link.stop_streaming()
            raise AbortError("interrupted before OFFBOARD: nothing commanded", hand_back=False)
        try:
            await self.link.start_offboard()
        except LinkError as exc:
            self.link.stop_streaming()
            raise AbortError(f"OFFBOARD refused: {exc}", hand_back=False) from None
        self._offboard = True
        self._start = st.position_ned  # type: ignore[assignment]
        self.link.send_statustext(mavlink.MAV_SEVERITY_INFO, "IBVS: lag calibration started")

    def _check(self) -> None:
        """The per-tick safety checks of the module docstring; raise Abort when one trips."""
        link, st = self.link, self.link.state
        if st.mode is not FlightMode.OFFBOARD:
            link.stop_streaming()  # at once: the vehicle is someone else's now
            raise AbortError(
                f"vehicle left OFFBOARD ({st.mode_label}): stopped commanding; it stays with"
                " whoever switched it",
                hand_back=False,
            )
        if not link.healthy():
            link.stop_streaming()
            raise AbortError(
                "telemetry lost: stopped commanding (the autopilot's offboard-loss failsafe holds)",
                hand_back=False,
            )
        if self._stop:
            raise AbortError("interrupted (SIGINT/SIGTERM)", hand_back=True)
        if st.attitude is None or st.position_ned is None or st.velocity_ned is None:
            raise AbortError("attitude, position or velocity telemetry missing", hand_back=True)
        roll, pitch = roll_pitch_of(st.attitude.q)
        why = outside_limits(
            self.limits, roll, pitch, st.position_ned, self._start, st.velocity_ned
        )
        if why is not None:
            raise AbortError(f"safety limit: {why}", hand_back=True)

    def _setpoint(self, seg: Segment, elapsed_s: float) -> Setpoint | None:
        """The setpoint of ``seg`` now, or None once the segment is over."""
        st = self.link.state
        pos, vel = st.position_ned, st.velocity_ned
        assert pos is not None and vel is not None
        if seg.kind == "recentre":
            if recentred(pos, self._start, vel, elapsed_s):
                return None
            if elapsed_s >= seg.duration_s:
                away = math.dist(pos, self._start)
                note = f"recentre ended after {seg.duration_s:g} s, {away:.2f} m from the start"
                log.warning(note)
                self.notes.append(note)
                return None
            return VelocitySetpoint(recentre_velocity(pos, self._start), None, 0.0)
        if elapsed_s >= seg.duration_s:
            return None
        if seg.hold_altitude:
            self._correction = altitude_correction(pos[2] - self._start[2], vel[2])
        thrust = attitude_thrust(
            self.hover, self._correction, seg.thrust_offset, seg.roll_rad, seg.pitch_rad
        )
        q = quat_from_euler(seg.roll_rad, seg.pitch_rad, self._yaw)
        return AttitudeSetpoint(q, 0.0, thrust)

    async def _fly(self, index: int, seg: Segment) -> None:
        t0 = self._now_us()
        first = True
        while True:
            self._check()
            self.recorder.poll_velocity(self.link.state.velocity_samples)
            sp = self._setpoint(seg, (self._now_us() - t0) / 1e6)
            if sp is None:
                return
            # The segment's first setpoint leaves at once: its send time is the step's time.
            self.link.set_setpoint(self.recorder.tag(sp, index), immediate=first)
            first = False
            await self.link.sleep_autopilot(TICK_S)

    async def _hand_back(self) -> None:
        """Hold (PX4 AUTO_LOITER / ArduCopter LOITER) as the daemon does, then stop streaming."""
        self.recorder.poll_velocity(self.link.state.velocity_samples)
        self.link.set_setpoint(hold_velocity())
        try:
            await self.link.hold()
            self.handed_back = True
        except LinkError as exc:
            self.handed_back = False
            note = f"hold refused ({exc}): the offboard-loss failsafe takes over"
            log.error(note)
            self.notes.append(note)
        finally:
            self.link.stop_streaming()
