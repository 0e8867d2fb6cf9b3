"""ArduCopter personality of the SITL autopilot: its mode numbers, GUIDED semantics, parameters.

The flight machinery is the PX4-like :class:`~sitl.autopilot.autopilot.Autopilot`; this module
only changes what ArduCopter does differently, as measured on ArduCopter SITL and as its source
reads:

- modes are ArduCopter's ``custom_mode`` numbers (:class:`CopterMode`); GUIDED and
  GUIDED_NOGPS drive the engine's offboard machinery, LOITER / ALT_HOLD and BRAKE the engine's
  hold, LAND its land, RTL its return, STABILIZE a hold (its manual throttle is not modelled);
- LOITER and ALT_HOLD climb at the rate the RC throttle stick asks (:mod:`.ardupilot_inputs`):
  with the SITL's default RC, throttle low, they descend at PILOT_SPEED_DN until they land, as
  ArduPilot SITL does; RC_CHANNELS_OVERRIDE moves the stick. BRAKE holds and ignores the stick;
- GUIDED accepts SET_POSITION_TARGET_LOCAL_NED only, GUIDED_NOGPS SET_ATTITUDE_TARGET only;
  entering GUIDED holds position until the first setpoint (no streaming needed first);
- GUIDED velocity (+ acceleration) targets are shaped as ArduCopter's position controller does
  (:mod:`sitl.autopilot.shaping`): the target velocity runs on with the acceleration between
  messages and the desired velocity follows it through a jerk-limited square-root controller
  (WPNAV_ACCEL, WPNAV_ACCEL_Z, PSC_JERK_XY, PSC_JERK_Z); the position the desired velocity
  integrates to is held as well unless GUID_OPTIONS bit 4 (16, DoNotStabilizePositionXY) is set;
- SET_ATTITUDE_TARGET is dropped (the last target stays) when its type_mask ignores the thrust
  or only some body rates (3: roll and pitch rate ignored, yaw rate given), or its quaternion
  is not of unit length; 7 flies the quaternion, 0 the quaternion with its body rates
  integrated into it between messages;
- NAV_TAKEOFF only in GUIDED, armed, param7 = altitude above home (m); the vehicle stays in
  GUIDED, holding the takeoff point;
- GUIDED timeout: ``GUID_TIMEOUT`` s without a setpoint and GUIDED stops (shaped to zero
  velocity, then holds), GUIDED_NOGPS holds level attitude at zero climb rate; the mode does not
  change (no PX4-style failsafe);
- SET_ATTITUDE_TARGET thrust in GUIDED_NOGPS: with ``GUID_OPTIONS`` bit 3 (8) clear it is a
  climb-rate command, 0.5 = hold altitude, 0..0.5 -> -WPNAV_SPEED_DN..0, 0.5..1 ->
  0..+WPNAV_SPEED_UP (cm/s params, as ArduCopter); with the bit set it is normalized thrust,
  divided by the cosine of the vehicle's tilt while ATC_ANGLE_BOOST is on (ArduCopter's angle
  boost), so a thrust that already holds altitude at a tilt climbs.

Frames and units as the engine: NED m, m/s; quaternions body FRD -> NED; climb rates are
positive up (m/s).

About 500 lines: one class per list item above would scatter one autopilot's personality;
the shaping and RC inputs already live in their own modules.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import IntEnum

from sitl.autopilot.ardupilot_inputs import (
    HOVER_THROTTLE_PWM,
    IGNORE_ATTITUDE,
    IGNORE_BODY_RATES,
    RcThrottle,
    attitude_target_dropped,
    pilot_climb_rate,
)
from sitl.autopilot.autopilot import ACCEPTED, DENIED, FAILED, SEV_CRITICAL, Autopilot
from sitl.autopilot.modes import Px4Mode
from sitl.autopilot.params import DEFAULT_PARAMS, validate_param
from sitl.autopilot.quat import Quat, from_euler, qmul, qnormalize, tilt_of, yaw_of
from sitl.autopilot.shaping import ShapingLimits, VelAccelShaper
from sitl.config import AutopilotConfig, VehicleConfig
from sitl.vehicle.sensors import Estimate

Vec3 = tuple[float, float, float]

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
G = 9.8
GUID_OPT_THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust
GUID_OPT_NO_POSITION_XY = 16  # bit 4: velocity control without holding the integrated position

# Vertical loop of the climb-rate semantics (ArduCopter's pos_z P and vel_z P, roughly).
CLIMB_POS_P = 1.0  # 1/s: altitude error -> climb rate
CLIMB_VEL_P = 4.0  # 1/s: climb-rate error -> acceleration
CLIMB_VEL_I = 2.0  # 1/s^2
CLIMB_INT_LIM = 4.0  # m/s^2
CLIMB_LEASH_M = 1.0  # the altitude target never runs further than this from the vehicle
STICK_LEASH_M = 1.0  # LOITER's altitude target under the throttle stick, likewise
ANGLE_BOOST_MIN_COS = 0.1  # ArduCopter bounds the angle boost at 1 / 0.1
NAN_YAW_RATE = float("nan")  # no yaw rate: hold the heading


class CopterMode(IntEnum):
    """ArduCopter ``custom_mode`` numbers this SITL implements."""

    STABILIZE = 0
    ALT_HOLD = 2
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    BRAKE = 17
    GUIDED_NOGPS = 20


GUIDED_MODES = (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS)
# Modes whose altitude follows the pilot's throttle stick (a climb rate).
STICK_CLIMB_MODES = (CopterMode.LOITER, CopterMode.ALT_HOLD)
# Modes in which ArduCopter sets MAV_MODE_FLAG_GUIDED_ENABLED (the autopilot flies itself).
AUTO_FLAG_MODES = (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS, CopterMode.RTL, CopterMode.LAND)

# name -> (default, MAVLink type); added to the engine's parameters.
ARDUCOPTER_PARAMS: dict[str, tuple[float, str]] = {
    "GUID_OPTIONS": (0, "INT32"),  # bitmask; bit 3 (8): attitude thrust is thrust, not climb
    "GUID_TIMEOUT": (3.0, "REAL32"),  # s without a setpoint before GUIDED stops (holds)
    "WPNAV_SPEED_UP": (250.0, "REAL32"),  # cm/s: climb rate at thrust 1 (climb-rate semantics)
    "WPNAV_SPEED_DN": (150.0, "REAL32"),  # cm/s: descent rate at thrust 0
    "WPNAV_ACCEL": (250.0, "REAL32"),  # cm/s^2: GUIDED's horizontal shaping acceleration
    "WPNAV_ACCEL_Z": (100.0, "REAL32"),  # cm/s^2: GUIDED's vertical shaping acceleration
    "PSC_JERK_XY": (5.0, "REAL32"),  # m/s^3: horizontal shaping jerk
    "PSC_JERK_Z": (5.0, "REAL32"),  # m/s^3: vertical shaping jerk
    "PILOT_SPEED_UP": (250.0, "REAL32"),  # cm/s: LOITER climb at full throttle stick
    "PILOT_SPEED_DN": (0.0, "REAL32"),  # cm/s: descent at zero stick (0: PILOT_SPEED_UP)
    "THR_DZ": (100.0, "REAL32"),  # throttle dead band around mid stick (0..1000 units)
    "RC_OVERRIDE_TIME": (3.0, "REAL32"),  # s an RC_CHANNELS_OVERRIDE lasts (0 off, < 0 ever)
    "ATC_ANGLE_BOOST": (1, "INT32"),  # 1: thrust divided by cos(tilt) (angle boost)
}
_RANGES = {
    "GUID_OPTIONS": (0.0, 1023.0),
    "GUID_TIMEOUT": (0.1, 5.0),
    "WPNAV_SPEED_UP": (10.0, 1000.0),
    "WPNAV_SPEED_DN": (10.0, 500.0),
    "WPNAV_ACCEL": (50.0, 500.0),
    "WPNAV_ACCEL_Z": (50.0, 500.0),
    "PSC_JERK_XY": (1.0, 20.0),
    "PSC_JERK_Z": (5.0, 50.0),
    "PILOT_SPEED_UP": (50.0, 500.0),
    "PILOT_SPEED_DN": (0.0, 500.0),
    "THR_DZ": (0.0, 300.0),
    "RC_OVERRIDE_TIME": (-1.0, 120.0),
    "ATC_ANGLE_BOOST": (0.0, 1.0),
}
ALL_PARAMS: dict[str, tuple[float, str]] = {**DEFAULT_PARAMS, **ARDUCOPTER_PARAMS}


def validate_arducopter_param(name: str, value: float) -> str | None:
    """Why ``value`` is not acceptable for ``name`` (ArduCopter's or the engine's), or None."""
    if name not in ARDUCOPTER_PARAMS:
        return validate_param(name, value)
    if not math.isfinite(value):
        return f"{name} must be finite"
    if ARDUCOPTER_PARAMS[name][1] == "INT32" and value != int(value):
        return f"{name} must be an integer"
    lo, hi = _RANGES[name]
    if not lo <= value <= hi:
        return f"{name} must be in [{lo:g}, {hi:g}]"
    return None


def climb_rate_of_thrust(thrust: float, up_m_s: float, down_m_s: float) -> float:
    """ArduCopter's climb-rate reading of SET_ATTITUDE_TARGET thrust (m/s, positive up).

    ``thrust`` is clamped to [0, 1]; 0.5 holds altitude, 1 climbs at ``up_m_s``, 0 descends
    at ``down_m_s``.
    """
    th = min(1.0, max(0.0, float(thrust)))
    if th >= 0.5:
        return (th - 0.5) * 2.0 * up_m_s
    return (th - 0.5) * 2.0 * down_m_s


def base_mode_flags(mode: CopterMode, armed: bool) -> int:
    """HEARTBEAT.base_mode as ArduCopter sends it (CUSTOM_MODE_ENABLED 1, MANUAL_INPUT 64,
    STABILIZE 16, GUIDED 8, SAFETY_ARMED 128)."""
    flags = 1 | 16 | 64
    if mode in AUTO_FLAG_MODES:
        flags |= 8
    if armed:
        flags |= 128
    return flags


class ClimbRateHold:
    """Normalized thrust that flies a climb-rate command under an externally given attitude.

    The altitude target integrates the commanded climb rate (so 0 holds the altitude the
    command started at, as ArduCopter's ``set_pos_target_z_from_climb_rate``); a P on altitude
    and a PI on climb rate give a vertical acceleration, which the linear thrust model turns
    into thrust, divided by the cosine of the tilt so the vertical component is kept.
    """

    def __init__(self, hover_throttle: float, thrust_range: tuple[float, float]) -> None:
        self.hover = hover_throttle
        self.lo, self.hi = thrust_range
        self.reset()

    def reset(self) -> None:
        self._alt_target: float | None = None
        self._integ = 0.0
        self._t_last: float | None = None

    def thrust(
        self, t: float, climb_sp_m_s: float, altitude_m: float, climb_m_s: float, q: Quat
    ) -> float:
        """Thrust for time t: climb setpoint and climb rate m/s (up), altitude m, attitude q."""
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        if self._alt_target is None:
            self._alt_target = altitude_m
        tgt = self._alt_target + climb_sp_m_s * dt
        self._alt_target = min(altitude_m + CLIMB_LEASH_M, max(altitude_m - CLIMB_LEASH_M, tgt))
        v_cmd = climb_sp_m_s + CLIMB_POS_P * (self._alt_target - altitude_m)
        err = v_cmd - climb_m_s
        self._integ = min(CLIMB_INT_LIM, max(-CLIMB_INT_LIM, self._integ + CLIMB_VEL_I * err * dt))
        acc_up = CLIMB_VEL_P * err + self._integ
        cos_tilt = max(0.5, math.cos(tilt_of(q)))
        th = self.hover * (1.0 + acc_up / G) / cos_tilt
        return min(self.hi, max(self.lo, th))


def angle_boosted(thrust: float, q: Quat) -> float:
    """ArduCopter's angle boost: ``thrust / cos(tilt)`` of the vehicle's attitude ``q``
    (bounded at 10x), faded out above 84 deg of tilt."""
    cos_tilt = math.cos(tilt_of(q))
    inverted = min(1.0, max(0.0, 10.0 * cos_tilt))
    return thrust * inverted / max(cos_tilt, ANGLE_BOOST_MIN_COS)


def integrate_body_rates(q: Quat, rates_frd: Vec3, dt: float) -> Quat:
    """``q`` (body FRD -> NED) turned by the body rates (rad/s) for ``dt`` s."""
    wx, wy, wz = (r * dt for r in rates_frd)
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-12:
        return q
    s = math.sin(0.5 * angle) / angle
    out = qnormalize(qmul(q, (math.cos(0.5 * angle), wx * s, wy * s, wz * s)))
    return q if out is None else out


class ArduCopterAutopilot(Autopilot):
    """The engine behind ArduCopter's modes (see the module docstring)."""

    mav_autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA
    fixed_rate_messages: frozenset[int] = frozenset()  # ArduCopter sets HEARTBEAT's rate too

    def __init__(
        self,
        cfg: AutopilotConfig,
        vehicle: VehicleConfig,
        params: dict[str, float],
        emit: Callable[[int, str], None],
    ) -> None:
        super().__init__(cfg, vehicle, params, emit)
        self.copter_mode = CopterMode.STABILIZE  # ArduCopter boots in STABILIZE
        self._climb = ClimbRateHold(self.hover_throttle, (self.cfg.thrust_min, self.cfg.thrust_max))
        self._climb_sp: float | None = None  # m/s up while the thrust is a climb command
        self._guided_stopped = False
        self._thrust_in = self.hover_throttle  # thrust as sent, before the angle boost
        self._att_rates: Vec3 | None = None  # body rates integrated into the attitude target
        self._t_att: float | None = None
        self._shaper = VelAccelShaper(self._shaping_limits())
        self._shaping = False  # GUIDED flies the shaper's trajectory (velocity targets)
        self.rc_throttle = RcThrottle()
        self.dropped_attitude: dict[str, int] = {}

    # ------------------------------------------------------------------ telemetry
    @property
    def custom_mode(self) -> int:
        return int(self.copter_mode)

    @property
    def base_mode_flags(self) -> int:
        return base_mode_flags(self.copter_mode, self.armed)

    def start_airborne(
        self, t: float, position_ned: Vec3, yaw_rad: float, ground_z_ned: float = 0.0
    ) -> None:
        """Flying, holding ``position_ned`` (NED m) at ``yaw_rad``, in LOITER, the RC's
        throttle stick at mid.

        A vehicle that starts hovering is one a pilot flies: with the stick low (the default RC,
        as on the ground) LOITER would sink it at PILOT_SPEED_DN before anything connected,
        and a companion that starts a second late would find it on the ground."""
        super().start_airborne(t, position_ned, yaw_rad, ground_z_ned)
        self.copter_mode = CopterMode.LOITER
        self.rc_throttle.default_pwm = HOVER_THROTTLE_PWM

    def _shaping_limits(self) -> ShapingLimits:
        return ShapingLimits(
            accel_xy=self.param("WPNAV_ACCEL") / 100.0,
            accel_z=self.param("WPNAV_ACCEL_Z") / 100.0,
            jerk_xy=self.param("PSC_JERK_XY"),
            jerk_z=self.param("PSC_JERK_Z"),
        )

    # ------------------------------------------------------------------ the loop
    def update(self, t: float, est: Estimate) -> tuple[float, float, float, float]:
        attitude = self._mode is Px4Mode.OFFBOARD and self._ob_kind in ("attitude", "rates")
        if attitude and self._att_rates is not None and self._ob_kind == "attitude":
            dt = 0.0 if self._t_att is None else max(0.0, t - self._t_att)
            self._ob_q = integrate_body_rates(self._ob_q, self._att_rates, dt)
        self._t_att = t
        if attitude and self._climb_sp is not None:
            self._ob_thrust = self._climb.thrust(
                t,
                self._climb_sp,
                self.home_ned[2] - est.position_ned[2],
                -est.velocity_ned[2],
                est.q,
            )
        elif attitude:
            thrust = self._thrust_in
            if int(self.param("ATC_ANGLE_BOOST")):
                thrust = angle_boosted(thrust, est.q)
            self._ob_thrust = min(self.cfg.thrust_max, max(self.cfg.thrust_min, thrust))
        return super().update(t, est)

    def _outer_loop(self, t: float, dt: float, est: Estimate) -> None:
        if self._mode is Px4Mode.OFFBOARD and self._ob_kind == "local" and self._shaping:
            if int(self.param("GUID_OPTIONS")) & GUID_OPT_NO_POSITION_XY:
                # DoNotStabilizePositionXY: the position target is where the vehicle is
                self._shaper.pos[0], self._shaper.pos[1] = est.position_ned[:2]
            self._ob_pos, self._ob_vel, self._ob_acc = self._shaper.step(dt)
        elif self._mode is Px4Mode.AUTO_LOITER and self.copter_mode in STICK_CLIMB_MODES:
            self._follow_throttle_stick(t, dt, est)
        super()._outer_loop(t, dt, est)

    def _follow_throttle_stick(self, t: float, dt: float, est: Estimate) -> None:
        """LOITER / ALT_HOLD: the altitude target moves at the stick's climb rate."""
        climb = pilot_climb_rate(
            self.rc_throttle.pwm(t, self.param("RC_OVERRIDE_TIME")),
            self.param("PILOT_SPEED_UP"),
            self.param("PILOT_SPEED_DN"),
            self.param("THR_DZ"),
        )
        if climb == 0.0 or dt <= 0.0:
            return
        x, y, z = self._hold_pos
        here = est.position_ned[2]
        z = min(here + STICK_LEASH_M, max(here - STICK_LEASH_M, z - climb * dt))
        self._hold_pos = (x, y, z)

    def _check_offboard_loss(self, t: float) -> None:
        """GUIDED timeout: stop (hold) and stay in the mode, as ArduCopter does."""
        if self._guided_stopped:
            return
        if self._ob_t is not None and t - self._ob_t <= self.param("GUID_TIMEOUT"):
            return
        self._guided_stopped = True
        if self.copter_mode is CopterMode.GUIDED_NOGPS:
            self._level_at_zero_climb()
        elif self._shaping and self._ob_kind == "local":
            self._shaper.set_target((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # shaped to a stop
            self._ob_yaw_rate = NAN_YAW_RATE
        elif self._est is not None:
            self._enter_hold(self._est, Px4Mode.AUTO_LOITER)
        else:
            self._mode = Px4Mode.AUTO_LOITER

    def _level_at_zero_climb(self) -> None:
        est = self._est
        yaw = yaw_of(est.q) if est is not None else 0.0
        self._ob_q = from_euler(0.0, 0.0, yaw)
        self._ob_yaw_ff = 0.0
        self._ob_kind = "attitude"
        self._att_rates = None
        self._climb.reset()
        self._climb_sp = 0.0

    # ------------------------------------------------------------------ RC
    def rc_override(self, t: float, channels: tuple[int, ...]) -> bool:
        """RC_CHANNELS_OVERRIDE (chan1_raw ..): only the throttle (channel 3) is modelled."""
        if len(channels) < 3:
            return False
        self.rc_throttle.override(t, int(channels[2]))
        return True

    # ------------------------------------------------------------------ commands
    def set_custom_mode(self, t: float, custom_mode: int) -> int:
        """SET_MODE with base_mode CUSTOM_MODE_ENABLED: custom_mode is the mode number."""
        return self.command_set_mode(t, int(custom_mode), 0)

    def command_set_mode(self, t: float, main: int, sub: int) -> int:
        """DO_SET_MODE param1 = 1 (custom), param2 = ArduCopter mode number (``main``)."""
        try:
            mode = CopterMode(int(main))
        except ValueError:
            self._emit(SEV_CRITICAL, f"Flight mode change failed: unknown mode {main}")
            return DENIED
        if mode is self.copter_mode:
            return ACCEPTED
        est = self._est
        self.copter_mode = mode
        self._guided_stopped = False
        self._shaping = False
        self._climb_sp = None
        self._att_rates = None
        self._climb.reset()
        if est is None:
            self._mode = Px4Mode.AUTO_LOITER
            return ACCEPTED
        if mode is CopterMode.LAND:
            self._enter_land(est)
        elif mode is CopterMode.RTL:
            self._hold_yaw = yaw_of(est.q)
            self._hold_pos = (self.home_ned[0], self.home_ned[1], est.position_ned[2])
            self._mode = Px4Mode.AUTO_RTL
        elif mode is CopterMode.GUIDED_NOGPS and self._in_air:
            self._mode = Px4Mode.OFFBOARD  # level attitude at zero climb until a setpoint
            self._ob_t = t
            self._level_at_zero_climb()
        else:  # GUIDED and BRAKE hold where they stop; LOITER / ALT_HOLD under the stick
            self._enter_hold(est, Px4Mode.AUTO_LOITER)
        return ACCEPTED

    def command_arm(self, t: float, arm: bool, force: bool) -> int:
        if arm and not self.armed and self.copter_mode in (CopterMode.RTL, CopterMode.LAND):
            self._emit(SEV_CRITICAL, "Arm: Mode not armable")
            return FAILED
        return super().command_arm(t, arm, force)

    def command_takeoff(self, t: float, altitude_amsl_m: float, home_alt_amsl_m: float) -> int:
        """NAV_TAKEOFF, ArduCopter's way: GUIDED and armed only, param7 = m above home."""
        rel = altitude_amsl_m  # ArduCopter reads param7 as the altitude above home
        if self.copter_mode is not CopterMode.GUIDED:
            self._emit(SEV_CRITICAL, "Takeoff: mode must be GUIDED")
            return FAILED
        if not self.armed:
            self._emit(SEV_CRITICAL, "Takeoff: not armed")
            return FAILED
        if not (math.isfinite(rel) and rel >= 0.5):
            self._emit(SEV_CRITICAL, "Takeoff: bad altitude")
            return DENIED
        est = self._est
        if est is None:
            return FAILED
        self._guided_stopped = False
        self._shaping = False
        return self._start_takeoff(est, rel)

    def command_land(self, t: float) -> int:
        return self.command_set_mode(t, CopterMode.LAND, 0)

    def command_hold(self, t: float) -> int:
        if self.copter_mode is CopterMode.LOITER and self._est is not None:
            self._enter_hold(self._est, Px4Mode.AUTO_LOITER)
            return ACCEPTED
        return self.command_set_mode(t, CopterMode.LOITER, 0)

    # ------------------------------------------------------------------ setpoints
    def setpoint_attitude(
        self,
        t: float,
        type_mask: int,
        q: tuple[float, float, float, float],
        body_rates: Vec3,
        thrust: float,
    ) -> bool:
        """SET_ATTITUDE_TARGET: GUIDED_NOGPS only; the type_mask read as ArduCopter reads it,
        thrust per GUID_OPTIONS (module docstring). False when dropped."""
        if self.copter_mode is not CopterMode.GUIDED_NOGPS:
            return False
        why = attitude_target_dropped(type_mask, q)
        if why is not None:
            self.dropped_attitude[why] = self.dropped_attitude.get(why, 0) + 1
            return False
        all_ignored = (type_mask & IGNORE_BODY_RATES) == IGNORE_BODY_RATES
        if type_mask & IGNORE_ATTITUDE and all_ignored:
            # Neither attitude nor rates: ArduCopter flies zero body rates.
            type_mask, body_rates = type_mask & ~IGNORE_BODY_RATES, (0.0, 0.0, 0.0)
        rates_ff = None if all_ignored or type_mask & IGNORE_ATTITUDE else body_rates
        if rates_ff is not None:
            # The rates turn the target between messages, not as a NED yaw feed-forward.
            type_mask |= IGNORE_BODY_RATES
        as_thrust = int(self.param("GUID_OPTIONS")) & GUID_OPT_THRUST_AS_THRUST
        if not super().setpoint_attitude(t, type_mask, q, body_rates, thrust):
            return False
        self._att_rates = None if rates_ff is None else (rates_ff[0], rates_ff[1], rates_ff[2])
        if as_thrust:
            self._climb_sp = None
            self._thrust_in = self._ob_thrust
        else:
            if self._climb_sp is None:
                self._climb.reset()
            self._climb_sp = climb_rate_of_thrust(
                thrust if math.isfinite(thrust) else 0.5,
                self.param("WPNAV_SPEED_UP") / 100.0,
                self.param("WPNAV_SPEED_DN") / 100.0,
            )
        self._engage_offboard()
        return True

    def setpoint_local_ned(
        self,
        t: float,
        frame: int,
        type_mask: int,
        pos: Vec3,
        vel: Vec3,
        acc: Vec3,
        yaw: float,
        yaw_rate: float,
    ) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED (NED m, m/s, m/s^2, rad, rad/s): GUIDED only. A
        velocity (+ acceleration) target is shaped (module docstring); others as the engine."""
        if self.copter_mode is not CopterMode.GUIDED:
            return False
        if not super().setpoint_local_ned(t, frame, type_mask, pos, vel, acc, yaw, yaw_rate):
            return False
        velocity = all(c != c for c in self._ob_pos) and all(c == c for c in self._ob_vel)
        if velocity:
            est = self._est
            if not self._shaping or self._mode is not Px4Mode.OFFBOARD:
                self._shaper.limits = self._shaping_limits()
                if est is not None:
                    self._shaper.reset(est.position_ned, est.velocity_ned)
                self._shaping = True
            accel = tuple(0.0 if c != c else c for c in self._ob_acc)
            self._shaper.set_target(self._ob_vel, accel)  # type: ignore[arg-type]
        else:
            self._shaping = False
        self._engage_offboard()
        return True

    def _engage_offboard(self) -> None:
        """A setpoint in a GUIDED mode: the engine follows it (ends a takeoff or a stop)."""
        self._guided_stopped = False
        if self._mode is not Px4Mode.OFFBOARD:
            est = self._est
            self._hold_yaw = yaw_of(est.q) if est is not None else self._hold_yaw
            self._yaw_sp_integrated = None
            self._mode = Px4Mode.OFFBOARD
