"""ArduCopter personality of the SITL autopilot: its mode numbers, GUIDED semantics, parameters.

The flight machinery is the PX4-like :class:`~sitl.autopilot.autopilot.Autopilot`; this module
only changes what ArduCopter does differently, as measured on ArduCopter SITL (MEASURED.md):

- modes are ArduCopter's ``custom_mode`` numbers (:class:`CopterMode`); GUIDED and
  GUIDED_NOGPS drive the engine's offboard machinery, LOITER (and STABILIZE / ALT_HOLD, which
  with no RC sticks centred hold) the engine's hold, LAND its land, RTL its return;
- GUIDED accepts SET_POSITION_TARGET_LOCAL_NED only, GUIDED_NOGPS SET_ATTITUDE_TARGET only;
  entering GUIDED holds position until the first setpoint (no streaming needed first);
- NAV_TAKEOFF only in GUIDED, armed, param7 = altitude above home (m); the vehicle stays in
  GUIDED, holding the takeoff point;
- GUIDED timeout: ``GUID_TIMEOUT`` s without a setpoint and GUIDED holds position, GUIDED_NOGPS
  holds level attitude at zero climb rate; the mode does not change (no PX4-style failsafe);
- SET_ATTITUDE_TARGET thrust in GUIDED_NOGPS: with ``GUID_OPTIONS`` bit 3 (8) clear it is a
  climb-rate command, 0.5 = hold altitude, 0..0.5 -> -WPNAV_SPEED_DN..0, 0.5..1 ->
  0..+WPNAV_SPEED_UP (cm/s params, as ArduCopter); with the bit set it is normalized thrust.

Frames and units as the engine: NED m, m/s; quaternions body FRD -> NED; climb rates are
positive up (m/s).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import IntEnum

from sitl.autopilot.autopilot import ACCEPTED, DENIED, FAILED, SEV_CRITICAL, Autopilot
from sitl.autopilot.modes import Px4Mode
from sitl.autopilot.params import DEFAULT_PARAMS, validate_param
from sitl.autopilot.quat import Quat, from_euler, tilt_of, yaw_of
from sitl.config import AutopilotConfig, VehicleConfig
from sitl.vehicle.sensors import Estimate

Vec3 = tuple[float, float, float]

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
G = 9.8
GUID_OPT_THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust

# Vertical loop of the climb-rate semantics (ArduCopter's pos_z P and vel_z P, roughly).
CLIMB_POS_P = 1.0  # 1/s: altitude error -> climb rate
CLIMB_VEL_P = 4.0  # 1/s: climb-rate error -> acceleration
CLIMB_VEL_I = 2.0  # 1/s^2
CLIMB_INT_LIM = 4.0  # m/s^2
CLIMB_LEASH_M = 1.0  # the altitude target never runs further than this from the vehicle


class CopterMode(IntEnum):
    """ArduCopter ``custom_mode`` numbers this SITL implements."""

    STABILIZE = 0
    ALT_HOLD = 2
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    GUIDED_NOGPS = 20


GUIDED_MODES = (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS)
# Modes in which ArduCopter sets MAV_MODE_FLAG_GUIDED_ENABLED (the autopilot flies itself).
AUTO_FLAG_MODES = (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS, CopterMode.RTL, CopterMode.LAND)

# name -> (default, MAVLink type); added to the engine's parameters.
ARDUCOPTER_PARAMS: dict[str, tuple[float, str]] = {
    "GUID_OPTIONS": (0, "INT32"),  # bitmask; bit 3 (8): attitude thrust is thrust, not climb
    "GUID_TIMEOUT": (3.0, "REAL32"),  # s without a setpoint before GUIDED stops (holds)
    "WPNAV_SPEED_UP": (250.0, "REAL32"),  # cm/s: climb rate at thrust 1 (climb-rate semantics)
    "WPNAV_SPEED_DN": (150.0, "REAL32"),  # cm/s: descent rate at thrust 0
}
_RANGES = {
    "GUID_OPTIONS": (0.0, 1023.0),
    "GUID_TIMEOUT": (0.1, 5.0),
    "WPNAV_SPEED_UP": (10.0, 1000.0),
    "WPNAV_SPEED_DN": (10.0, 500.0),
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
        """Flying, holding ``position_ned`` (NED m) at ``yaw_rad``, in LOITER."""
        super().start_airborne(t, position_ned, yaw_rad, ground_z_ned)
        self.copter_mode = CopterMode.LOITER

    # ------------------------------------------------------------------ the loop
    def update(self, t: float, est: Estimate) -> tuple[float, float, float, float]:
        attitude = self._mode is Px4Mode.OFFBOARD and self._ob_kind in ("attitude", "rates")
        if attitude and self._climb_sp is not None:
            self._ob_thrust = self._climb.thrust(
                t,
                self._climb_sp,
                self.home_ned[2] - est.position_ned[2],
                -est.velocity_ned[2],
                est.q,
            )
        return super().update(t, est)

    def _check_offboard_loss(self, t: float) -> None:
        """GUIDED timeout: stop (hold) and stay in the mode, as ArduCopter does."""
        if self._guided_stopped:
            return
        if self._ob_t is not None and t - self._ob_t <= self.param("GUID_TIMEOUT"):
            return
        self._guided_stopped = True
        if self.copter_mode is CopterMode.GUIDED_NOGPS:
            self._level_at_zero_climb()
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
        self._climb.reset()
        self._climb_sp = 0.0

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
        self._climb_sp = None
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
        else:  # GUIDED holds where it stops until a setpoint; LOITER and no-stick modes hold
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
        """SET_ATTITUDE_TARGET: GUIDED_NOGPS only; thrust per GUID_OPTIONS (module docstring)."""
        if self.copter_mode is not CopterMode.GUIDED_NOGPS:
            return False
        as_thrust = int(self.param("GUID_OPTIONS")) & GUID_OPT_THRUST_AS_THRUST
        if not super().setpoint_attitude(t, type_mask, q, body_rates, thrust):
            return False
        if as_thrust:
            self._climb_sp = None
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
        """SET_POSITION_TARGET_LOCAL_NED (NED m, m/s, m/s^2, rad, rad/s): GUIDED only."""
        if self.copter_mode is not CopterMode.GUIDED:
            return False
        if not super().setpoint_local_ned(t, frame, type_mask, pos, vel, acc, yaw, yaw_rate):
            return False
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
