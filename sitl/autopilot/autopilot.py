"""The SITL's embedded PX4-like multicopter autopilot: modes, arming, offboard, failsafe.

One call of :meth:`Autopilot.update` per physics step turns the state estimate into four
normalized motor commands. Inside, like PX4's multicopter stack:

    mode logic / offboard setpoint  --(position_rate_hz)-->  position + velocity control
      -> attitude + thrust setpoint --(control_rate_hz)-->  attitude P -> body-rate PID
      -> normalized torques -> quad X mixer -> motors

Frames: positions, velocities, accelerations NED (m, m/s, m/s^2), attitudes as quaternions
(w, x, y, z) rotating body FRD -> NED, body rates FRD (rad/s). Time t is simulation time (s).
Commands return MAV_RESULT codes and report refusals through ``emit`` (STATUSTEXT) with PX4's
wording where PX4 has one.

About 600 lines: the mode machine, arming checks, takeoff/land/return, offboard and its loss
failsafe act on one shared state and each other's transitions; the loops themselves live in
their own modules (attitude_control, position_control, mixer, land_detector).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from sitl.autopilot.attitude_control import AttitudeController
from sitl.autopilot.land_detector import LANDED, TOOK_OFF, LandDetector
from sitl.autopilot.mixer import mix
from sitl.autopilot.modes import (
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    Px4Mode,
    decode_custom_mode,
)
from sitl.autopilot.offboard import decode_attitude_target, decode_local_ned
from sitl.autopilot.params import DEFAULT_PARAMS, OBL_LAND, OBL_POSCTL
from sitl.autopilot.position_control import Limits, PositionController
from sitl.autopilot.quat import Quat, from_euler, yaw_of
from sitl.autopilot.rate_control import RateController
from sitl.config import AutopilotConfig, VehicleConfig
from sitl.vehicle.sensors import Estimate

G = 9.8
NAN = float("nan")
Vec3 = tuple[float, float, float]
_NAN3: Vec3 = (NAN, NAN, NAN)

# MAV_RESULT
ACCEPTED = 0
TEMPORARILY_REJECTED = 1
DENIED = 2
FAILED = 4

# MAV_SEVERITY
SEV_CRITICAL = 2
SEV_WARNING = 4
SEV_NOTICE = 5
SEV_INFO = 6

OFFBOARD_STREAM_S = 0.5  # a setpoint younger than this means "streaming" (> 2 Hz)
TAKEOFF_ACCEPT_M = 0.1  # altitude error at which AUTO_TAKEOFF hands over to AUTO_LOITER
BRAKE_ACCEL = 3.0  # m/s^2 assumed for the hold point ahead of a moving vehicle


class Autopilot:
    """PX4-like autopilot of the SITL (see the module docstring for frames and units)."""

    mav_autopilot = 12  # HEARTBEAT.autopilot: MAV_AUTOPILOT_PX4
    # Message ids whose rate SET_MESSAGE_INTERVAL cannot change: PX4 answers MAV_RESULT_FAILED
    # for HEARTBEAT (0), which stays at 1 Hz.
    fixed_rate_messages: frozenset[int] = frozenset({0})

    def __init__(
        self,
        cfg: AutopilotConfig,
        vehicle: VehicleConfig,
        params: dict[str, float],
        emit: Callable[[int, str], None],
    ) -> None:
        self.cfg = cfg
        self.params = params
        self._emit = emit
        self.hover_throttle = vehicle.mass_kg * G / (4.0 * vehicle.rotor_thrust_max_n)
        self._att = AttitudeController(cfg.att_p, cfg.rate_max_rad_s)
        self._rate = RateController(cfg.rate_p, cfg.rate_i, cfg.rate_d)
        self._pos = PositionController(
            cfg.pos_p,
            cfg.vel_p,
            cfg.vel_i,
            cfg.vel_d,
            self.hover_throttle,
            cfg.thrust_min,
            cfg.thrust_max,
            cfg.tilt_max_rad,
        )
        self._ctrl_dt = 1.0 / cfg.control_rate_hz
        self._pos_dt = 1.0 / cfg.position_rate_hz
        self._idle = (cfg.thrust_min,) * 4
        self._zero = (0.0, 0.0, 0.0, 0.0)

        self.armed = False
        self._mode = Px4Mode.AUTO_LOITER  # PX4 idles on the ground in Hold
        self._land = LandDetector()
        self.home_ned: Vec3 = (0.0, 0.0, 0.0)
        self._t_arm = 0.0
        self._flown_since_arm = False
        self._t_landed: float | None = None
        self._next_ctrl_t = -math.inf
        self._next_pos_t = -math.inf
        self._next_detect_t = -math.inf
        self._t_pos_last: float | None = None
        self._t_ctrl_last: float | None = None
        self._est: Estimate | None = None
        self._motors: tuple[float, float, float, float] = self._zero

        # setpoints of the outer loop, consumed by the inner loop
        self._q_sp: Quat = (1.0, 0.0, 0.0, 0.0)
        self._thrust_sp = 0.0
        self._yaw_ff = 0.0
        self._rates_sp: Vec3 = (0.0, 0.0, 0.0)
        self.position_target: tuple[Vec3, Vec3, Vec3, float, float] = (
            _NAN3,
            _NAN3,
            _NAN3,
            NAN,
            NAN,
        )
        # mode targets
        self._hold_pos: Vec3 = (0.0, 0.0, 0.0)
        self._hold_yaw = 0.0
        self._takeoff_z = 0.0
        self._yaw_sp_integrated: float | None = None

        # offboard: the last accepted setpoint and its kind ("attitude", "rates", "local")
        self._ob_t: float | None = None
        self._ob_kind: str | None = None
        self._ob_q: Quat = (1.0, 0.0, 0.0, 0.0)
        self._ob_rates: Vec3 = (0.0, 0.0, 0.0)
        self._ob_thrust = self.hover_throttle
        self._ob_yaw_ff = 0.0
        self._ob_pos: Vec3 = _NAN3
        self._ob_vel: Vec3 = _NAN3
        self._ob_acc: Vec3 = _NAN3
        self._ob_yaw = NAN
        self._ob_yaw_rate = NAN

    # ------------------------------------------------------------------ telemetry
    @property
    def _in_air(self) -> bool:
        return self._land.in_air

    @property
    def mode(self) -> Px4Mode:
        return self._mode

    @property
    def main_mode(self) -> int:
        return self._mode.main

    @property
    def sub_mode(self) -> int:
        return self._mode.sub

    @property
    def custom_mode(self) -> int:
        return self._mode.custom_mode

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 ON_GROUND, 2 IN_AIR, 3 TAKEOFF, 4 LANDING."""
        if not self._in_air:
            return LANDED_ON_GROUND
        if self._mode is Px4Mode.AUTO_TAKEOFF:
            return LANDED_TAKEOFF
        if self._mode is Px4Mode.AUTO_LAND:
            return LANDED_LANDING
        return LANDED_IN_AIR

    @property
    def attitude_target(self) -> tuple[Quat, Vec3, float]:
        """(q_sp body FRD -> NED, body rate setpoint FRD rad/s, normalized thrust)."""
        return self._q_sp, self._rates_sp, self._thrust_sp

    def param(self, name: str) -> float:
        """Current value of a PX4 parameter (the live store, else its default)."""
        v = self.params.get(name)
        return float(DEFAULT_PARAMS[name][0]) if v is None else float(v)

    # ------------------------------------------------------------------ set-up
    def start_airborne(
        self, t: float, position_ned: Vec3, yaw_rad: float, ground_z_ned: float = 0.0
    ) -> None:
        """Start armed and flying, holding ``position_ned`` (NED m) at ``yaw_rad`` in
        AUTO_LOITER; home is the ground below, at ``ground_z_ned`` (NED m) in the estimate."""
        self.armed = True
        self._land.reset(in_air=True)
        self._flown_since_arm = True
        self._t_arm = t
        self.home_ned = (float(position_ned[0]), float(position_ned[1]), float(ground_z_ned))
        self._mode = Px4Mode.AUTO_LOITER
        self._hold_pos = tuple(float(c) for c in position_ned)  # type: ignore[assignment]
        self._hold_yaw = float(yaw_rad)
        self._q_sp = from_euler(0.0, 0.0, yaw_rad)
        self._thrust_sp = self.hover_throttle
        self._pos.reset()
        self._rate.reset()

    def trim_hover(self, q: Quat, push_ned: Vec3) -> None:
        """The airborne start hovers in a steady push ``push_ned`` (m/s^2, NED: the wind's drag
        at rest, a constant disturbance): its velocity loop's integrator holds ``-push_ned``
        and its setpoints are the trimmed attitude ``q`` (body FRD -> NED) and the thrust
        that cancels it (:func:`sitl.vehicle.trim.hover_trim`)."""
        self._pos.preload((-push_ned[0], -push_ned[1], -push_ned[2]))
        self._q_sp = q
        f = math.sqrt(push_ned[0] ** 2 + push_ned[1] ** 2 + (G + push_ned[2]) ** 2)
        self._thrust_sp = self.hover_throttle * f / G

    # ------------------------------------------------------------------ the loop
    def update(self, t: float, est: Estimate) -> tuple[float, float, float, float]:
        """Motor commands (normalized [0, 1], PX4 quad X order) for the estimate at time t."""
        self._est = est
        if self._mode is Px4Mode.OFFBOARD:
            self._check_offboard_loss(t)
        if t >= self._next_detect_t - 1e-9:
            # the land detector runs at the position-loop rate, as PX4's does (50 Hz)
            self._next_detect_t = max(self._next_detect_t + self._pos_dt, t + 0.5 * self._pos_dt)
            self._update_land_detector(t, est)
        if self.armed and not self._in_air:
            self._auto_disarm(t)
        if not self.armed:
            self._motors = self._zero
            self._thrust_sp = 0.0
            self._reset_controllers()
            return self._motors
        flying = self._in_air or self._mode in (Px4Mode.OFFBOARD, Px4Mode.AUTO_TAKEOFF)
        if not flying:
            # armed on the ground in Hold/Position/Land: spin at idle, keep loops reset
            self._motors = self._idle
            self._thrust_sp = self.cfg.thrust_min
            self._reset_controllers()
            return self._motors
        if t >= self._next_pos_t - 1e-9:
            dt = 0.0 if self._t_pos_last is None else t - self._t_pos_last
            self._t_pos_last = t
            self._next_pos_t = max(self._next_pos_t + self._pos_dt, t + 0.5 * self._pos_dt)
            self._outer_loop(t, dt, est)
        if t >= self._next_ctrl_t - 1e-9:
            dt = self._ctrl_dt if self._t_ctrl_last is None else t - self._t_ctrl_last
            self._t_ctrl_last = t
            self._next_ctrl_t = max(self._next_ctrl_t + self._ctrl_dt, t + 0.5 * self._ctrl_dt)
            self._inner_loop(dt, est)
        return self._motors

    def _reset_controllers(self) -> None:
        self._rate.reset()
        self._pos.reset()
        self._t_pos_last = None
        self._t_ctrl_last = None

    def _limits(self) -> Limits:
        return Limits(
            xy=self.param("MPC_XY_VEL_MAX"),
            up=self.param("MPC_Z_VEL_MAX_UP"),
            down=self.param("MPC_Z_VEL_MAX_DN"),
        )

    def _outer_loop(self, t: float, dt: float, est: Estimate) -> None:
        """Mode logic and position/velocity control (at position_rate_hz)."""
        mode = self._mode
        p = est.position_ned
        yaw = yaw_of(est.q)
        limits = self._limits()
        if mode is Px4Mode.OFFBOARD:
            if self._ob_kind != "local":
                # attitude/rate setpoints go straight to the inner loop; the position loop
                # restarts fresh when velocity setpoints come back (no stale D or I state)
                self._pos.reset()
                return
            pos_sp, vel_ff, acc_ff = self._ob_pos, self._ob_vel, self._ob_acc
            yaw_rate = self._ob_yaw_rate
            if math.isfinite(self._ob_yaw):
                yaw_sp = self._ob_yaw
                self._yaw_sp_integrated = None
            elif math.isfinite(yaw_rate):
                # yaw-rate only: integrate a yaw setpoint so the heading follows the rate
                ys = yaw if self._yaw_sp_integrated is None else self._yaw_sp_integrated
                ys += yaw_rate * dt
                if abs(math.remainder(ys - yaw, 2.0 * math.pi)) > 0.5:
                    ys = yaw  # saturated or blocked: do not wind up the heading error
                self._yaw_sp_integrated = ys
                yaw_sp = ys
            else:
                yaw_sp = self._hold_yaw
            yaw_ff = yaw_rate if math.isfinite(yaw_rate) else 0.0
            self.position_target = (pos_sp, vel_ff, acc_ff, self._ob_yaw, self._ob_yaw_rate)
        else:
            yaw_sp = self._hold_yaw
            yaw_ff = 0.0
            vel_ff = _NAN3
            acc_ff = _NAN3
            if mode is Px4Mode.AUTO_TAKEOFF:
                hx, hy, _ = self._hold_pos
                pos_sp = (hx, hy, self._takeoff_z)
                limits = Limits(limits.xy, min(limits.up, self.param("MPC_TKO_SPEED")), limits.down)
                if p[2] <= self._takeoff_z + TAKEOFF_ACCEPT_M:
                    self._mode = Px4Mode.AUTO_LOITER
                    self._hold_pos = pos_sp
            elif mode is Px4Mode.AUTO_LAND:
                hx, hy, _ = self._hold_pos
                pos_sp = (hx, hy, NAN)
                speed = self.param("MPC_LAND_SPEED")
                vel_ff = (NAN, NAN, speed)
                limits = Limits(limits.xy, limits.up, max(limits.down, speed))
            elif mode is Px4Mode.AUTO_RTL:
                pos_sp = self._hold_pos
                v = est.velocity_ned
                near = math.hypot(p[0] - pos_sp[0], p[1] - pos_sp[1]) < 0.3
                if near and math.hypot(v[0], v[1]) < 0.3:
                    self._enter_land(est, (pos_sp[0], pos_sp[1]))
            else:  # AUTO_LOITER, POSCTL (no sticks in the SITL: hold position)
                pos_sp = self._hold_pos
            self.position_target = (pos_sp, vel_ff, acc_ff, yaw_sp, NAN)
        self._q_sp, self._thrust_sp = self._pos.update(
            dt, p, est.velocity_ned, pos_sp, vel_ff, acc_ff, yaw_sp, limits
        )
        self._yaw_ff = yaw_ff

    def _inner_loop(self, dt: float, est: Estimate) -> None:
        """Attitude P, body-rate PID and mixer (at control_rate_hz)."""
        kind = self._ob_kind if self._mode is Px4Mode.OFFBOARD else None
        if kind == "attitude":
            self._q_sp = self._ob_q
            self._thrust_sp = self._ob_thrust
            rates = self._att.update(est.q, self._ob_q, self._ob_yaw_ff)
        elif kind == "rates":
            self._q_sp = est.q  # no attitude setpoint: report the attitude being flown
            self._thrust_sp = self._ob_thrust
            rates = self._ob_rates
        else:
            rates = self._att.update(est.q, self._q_sp, self._yaw_ff)
        self._rates_sp = rates
        tx, ty, tz = self._rate.update(rates, est.rates_frd, dt, integrate=self._in_air)
        self._motors = mix(self._thrust_sp, tx, ty, tz)

    # ------------------------------------------------------------------ detectors
    def _altitude(self, est: Estimate) -> float:
        return self.home_ned[2] - est.position_ned[2]

    def _update_land_detector(self, t: float, est: Estimate) -> None:
        event = self._land.update(
            t,
            self._altitude(est),
            est.velocity_ned,
            self._thrust_sp,
            self.hover_throttle,
            self.armed,
        )
        if event == TOOK_OFF:
            self._flown_since_arm = True
            self._t_landed = None
        elif event == LANDED:
            self._t_landed = t
            if self.armed:
                self._emit(SEV_INFO, "Landing detected")

    def _auto_disarm(self, t: float) -> None:
        if self._in_air:
            return
        if self._t_landed is not None and self._flown_since_arm:
            delay = self.param("COM_DISARM_LAND")
            if delay > 0.0 and t - self._t_landed >= delay:
                self._disarm("Disarmed by landing")
        elif not self._flown_since_arm and self._mode is not Px4Mode.AUTO_TAKEOFF:
            delay = self.param("COM_DISARM_PRFLT")
            if delay > 0.0 and t - self._t_arm >= delay:
                self._disarm("Disarmed by auto preflight disarming")

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._t_landed = None
        self._emit(SEV_INFO, why)

    def _check_offboard_loss(self, t: float) -> None:
        timeout = self.param("COM_OF_LOSS_T")
        if self._ob_t is not None and t - self._ob_t <= timeout:
            return
        est = self._est
        action = int(self.param("COM_OBL_RC_ACT"))
        if self.armed:
            name = {OBL_POSCTL: "Position", OBL_LAND: "Land"}.get(action, "Hold")
            self._emit(SEV_CRITICAL, f"Failsafe activated: offboard signal lost, {name}")
        if est is None:
            self._mode = Px4Mode.AUTO_LOITER
            return
        if action == OBL_LAND:
            self._enter_land(est)
        elif action == OBL_POSCTL:
            self._enter_hold(est, Px4Mode.POSCTL)
        else:
            self._enter_hold(est, Px4Mode.AUTO_LOITER)

    # ------------------------------------------------------------------ mode entry
    def _enter_hold(self, est: Estimate, mode: Px4Mode) -> None:
        """Hold the point where the vehicle stops from its current velocity."""
        p, v = est.position_ned, est.velocity_ned
        speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        k = speed / (2.0 * BRAKE_ACCEL)
        self._hold_pos = (p[0] + k * v[0], p[1] + k * v[1], p[2] + k * v[2])
        self._hold_yaw = yaw_of(est.q)
        self._mode = mode

    def _enter_land(self, est: Estimate, xy: tuple[float, float] | None = None) -> None:
        """Descend at MPC_LAND_SPEED over ``xy`` (NED m; default: where the vehicle is)."""
        p = est.position_ned
        self._hold_pos = p if xy is None else (xy[0], xy[1], p[2])
        self._hold_yaw = yaw_of(est.q)
        self._mode = Px4Mode.AUTO_LAND

    # ------------------------------------------------------------------ commands
    def command_arm(self, t: float, arm: bool, force: bool) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM; ``force`` is param2 = 21196."""
        if arm:
            if self.armed:
                return ACCEPTED
            if self._in_air and not force:
                self._emit(SEV_CRITICAL, "Arming denied: vehicle not landed")
                return TEMPORARILY_REJECTED
            if self._mode is Px4Mode.OFFBOARD and not self._offboard_streaming(t):
                self._emit(SEV_CRITICAL, "Arming denied: no offboard signal")
                return TEMPORARILY_REJECTED
            self.armed = True
            self._t_arm = t
            self._flown_since_arm = self._in_air
            self._t_landed = None
            est = self._est
            if est is not None and not self._in_air:
                self.home_ned = est.position_ned
                self._hold_pos = est.position_ned
                self._hold_yaw = yaw_of(est.q)
            self._reset_controllers()
            self._emit(SEV_INFO, "Armed by external command")
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self._in_air and not force:
            self._emit(SEV_CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self._disarm("Disarmed by external command")
        return ACCEPTED

    def _offboard_streaming(self, t: float) -> bool:
        return self._ob_t is not None and t - self._ob_t <= OFFBOARD_STREAM_S

    def set_custom_mode(self, t: float, custom_mode: int) -> int:
        """SET_MODE with base_mode CUSTOM_MODE_ENABLED: PX4's main << 16 | sub << 24."""
        return self.command_set_mode(t, *decode_custom_mode(custom_mode))

    def command_set_mode(self, t: float, main: int, sub: int) -> int:
        """MAV_CMD_DO_SET_MODE with PX4's (main, sub) custom mode."""
        mode = Px4Mode.from_main_sub(int(main), int(sub))
        if mode is None:
            self._emit(SEV_CRITICAL, f"Unknown mode {main}.{sub}")
            return DENIED
        if mode is self._mode:
            return ACCEPTED
        est = self._est
        if mode in (Px4Mode.MANUAL, Px4Mode.ALTCTL):
            self._emit(SEV_CRITICAL, "Switching to manual modes is not possible: no RC")
            return DENIED
        if mode is Px4Mode.AUTO_MISSION:
            self._emit(SEV_CRITICAL, "Mission mode not available: no valid mission")
            return DENIED
        if mode is Px4Mode.OFFBOARD:
            if not self._offboard_streaming(t):
                self._emit(SEV_CRITICAL, "Switching to Offboard is currently not available")
                return TEMPORARILY_REJECTED
            self._hold_yaw = yaw_of(est.q) if est is not None else self._hold_yaw
            self._yaw_sp_integrated = None
            self._mode = Px4Mode.OFFBOARD
            return ACCEPTED
        if est is None:
            self._mode = mode
            return ACCEPTED
        if mode is Px4Mode.AUTO_TAKEOFF:
            return self._start_takeoff(est, self.param("MIS_TAKEOFF_ALT"))
        if mode is Px4Mode.AUTO_LAND:
            self._enter_land(est)
        elif mode is Px4Mode.AUTO_RTL:
            self._hold_yaw = yaw_of(est.q)
            self._hold_pos = (self.home_ned[0], self.home_ned[1], est.position_ned[2])
            self._mode = Px4Mode.AUTO_RTL
        else:
            self._enter_hold(est, mode)
        return ACCEPTED

    def command_takeoff(self, t: float, altitude_amsl_m: float, home_alt_amsl_m: float) -> int:
        """MAV_CMD_NAV_TAKEOFF: climb at MPC_TKO_SPEED to param7 (AMSL m), then AUTO_LOITER.
        A NaN altitude means MIS_TAKEOFF_ALT above home, as in PX4."""
        if math.isfinite(altitude_amsl_m):
            rel = altitude_amsl_m - home_alt_amsl_m
        else:
            rel = self.param("MIS_TAKEOFF_ALT")
        if not rel >= 0.5:
            self._emit(SEV_CRITICAL, f"Takeoff denied: altitude {rel:.1f} m above home too low")
            return DENIED
        est = self._est
        if est is None:
            return TEMPORARILY_REJECTED
        return self._start_takeoff(est, rel)

    def _start_takeoff(self, est: Estimate, rel_alt: float) -> int:
        if not self._in_air:
            self.home_ned = est.position_ned  # PX4 sets home where it takes off
        target_z = self.home_ned[2] - rel_alt
        if self._in_air and est.position_ned[2] <= target_z:
            self._emit(SEV_INFO, "Already higher than takeoff altitude")
            self._enter_hold(est, Px4Mode.AUTO_LOITER)
            return ACCEPTED
        self._takeoff_z = target_z
        self._hold_pos = (est.position_ned[0], est.position_ned[1], target_z)
        self._hold_yaw = yaw_of(est.q)
        self._mode = Px4Mode.AUTO_TAKEOFF
        return ACCEPTED

    def command_land(self, t: float) -> int:
        """MAV_CMD_NAV_LAND: descend at MPC_LAND_SPEED here, detect landing, disarm."""
        return self.command_set_mode(t, *Px4Mode.AUTO_LAND.value)

    def command_hold(self, t: float) -> int:
        """AUTO_LOITER at the current position (re-centred even if already holding)."""
        est = self._est
        if est is None:
            self._mode = Px4Mode.AUTO_LOITER
            return ACCEPTED
        self._enter_hold(est, Px4Mode.AUTO_LOITER)
        return ACCEPTED

    def rc_override(self, t: float, channels: tuple[int, ...]) -> bool:
        """RC_CHANNELS_OVERRIDE (PWM per channel): no RC is modelled here, so False."""
        return False

    # ------------------------------------------------------------------ offboard setpoints
    def setpoint_attitude(
        self,
        t: float,
        type_mask: int,
        q: tuple[float, float, float, float],
        body_rates: Vec3,
        thrust: float,
    ) -> bool:
        """SET_ATTITUDE_TARGET, decoded (see sitl.autopilot.offboard). False, and nothing
        changes, if PX4 would reject it."""
        cfg = self.cfg
        sp = decode_attitude_target(
            type_mask,
            q,
            body_rates,
            thrust,
            (cfg.thrust_min, cfg.thrust_max),
            cfg.rate_max_rad_s,
            cfg.tilt_max_rad,
        )
        if sp is None:
            return False
        if sp.thrust is not None:
            self._ob_thrust = sp.thrust
        elif self._ob_kind not in ("attitude", "rates"):
            self._ob_thrust = self.hover_throttle  # thrust ignored: hold hover, not zero
        if sp.q is None:
            self._ob_rates = sp.rates
            self._ob_kind = "rates"
        else:
            self._ob_q = sp.q
            self._ob_yaw_ff = sp.yaw_rate_ff
            self._ob_kind = "attitude"
        self._ob_t = t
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
        """SET_POSITION_TARGET_LOCAL_NED, decoded (NED m, m/s, m/s^2, rad, rad/s; see
        sitl.autopilot.offboard). False, and nothing changes, if PX4 would reject it."""
        est = self._est
        sp = decode_local_ned(
            frame,
            type_mask,
            pos,
            vel,
            acc,
            yaw,
            yaw_rate,
            None if est is None else est.position_ned,
            0.0 if est is None else yaw_of(est.q),
            self.cfg.rate_max_rad_s[2],
        )
        if sp is None:
            return False
        self._ob_pos, self._ob_vel, self._ob_acc = sp.pos, sp.vel, sp.acc
        self._ob_yaw, self._ob_yaw_rate = sp.yaw, sp.yaw_rate
        if self._ob_kind != "local":
            self._yaw_sp_integrated = None
        self._ob_kind = "local"
        self._ob_t = t
        return True
