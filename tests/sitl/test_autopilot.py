"""The SITL's PX4-like autopilot (sitl/autopilot) flying the real vehicle model.

Every test closes the loop through the physics (sitl/vehicle): estimate -> autopilot ->
motors -> RK4, at the profile's 250 Hz. Performance bounds the controllers must meet:
- 10 deg roll/pitch step: 10-90 % rise < 0.15 s, overshoot < 10 % (at 250 Hz and 100 Hz);
- 30 deg yaw step: rise < 0.7 s, overshoot < 15 %;
- 1 m/s velocity step: overshoot < 20 %, within 5 % after 6 s, altitude within 5 cm;
- hold under the paper's disturbance (|w| <= 0.015 m/s^2): within 3 cm.

About 800 lines: one file per module under test, and the autopilot is the SITL's largest
(modes, arming, offboard and its failsafe, each closed through the physics).
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.autopilot import DEFAULT_PARAMS, Autopilot, Px4Mode, validate_param
from sitl.autopilot.mixer import mix
from sitl.autopilot.modes import custom_mode, decode_custom_mode
from sitl.autopilot.offboard import decode_attitude_target, decode_local_ned
from sitl.autopilot.params import default_values
from sitl.autopilot.quat import euler_of, from_euler
from sitl.config import AutopilotConfig, DisturbanceConfig, SensorNoiseConfig, VehicleConfig
from sitl.vehicle import G, Quadrotor, Sensors, make_disturbance
from sitl.vehicle.rotors import quad_x, wrench_rows

DT = 1.0 / 250.0
ACCEPTED, TEMPORARILY_REJECTED, DENIED = 0, 1, 2
MASK_ATTITUDE = 7  # MAVSDK set_attitude: body rates ignored
MASK_ATTITUDE_YAW_RATE = 3  # attitude + body yaw rate feed-forward
MASK_VELOCITY = 2503  # MAVSDK set_velocity_ned: velocity + yaw
MASK_VEL_ACC_YAW_RATE = 0b0000_0100_0000_0111  # velocity + acceleration + yaw rate (1031)
MASK_POSITION = 0b0000_1101_1111_1000  # position only (3576)
NAN = float("nan")


class Flight:
    """Vehicle + sensors + autopilot + disturbance stepped together, as sitl/sim.py does."""

    def __init__(
        self,
        airborne: bool = True,
        position=(0.0, 0.0, -3.0),
        yaw: float = 0.0,
        ap_cfg: AutopilotConfig | None = None,
        disturbance: DisturbanceConfig | None = None,
        noise: SensorNoiseConfig | None = None,
        params: dict[str, float] | None = None,
        vehicle: VehicleConfig | None = None,
    ) -> None:
        vc = vehicle or VehicleConfig()
        self.veh = Quadrotor(vc, position, yaw, hovering=airborne)
        self.params = default_values()
        self.params.update(params or {})
        self.texts: list[tuple[float, int, str]] = []
        self.ap = Autopilot(
            ap_cfg or AutopilotConfig(),
            vc,
            self.params,
            lambda sev, text: self.texts.append((self.t, sev, text)),
        )
        self.sensors = Sensors(noise or SensorNoiseConfig())
        self.dist = make_disturbance(disturbance or DisturbanceConfig())
        self.t = 0.0
        if airborne:
            self.ap.start_airborne(0.0, position, yaw)
        self.est = self.sensors.measure(self.veh)

    @property
    def hover(self) -> float:
        return self.veh.hover_throttle

    def step(self) -> None:
        m = self.ap.update(self.t, self.est)
        self.veh.step(DT, m, self.dist.accel_ned(self.t))
        self.t += DT
        self.est = self.sensors.measure(self.veh)

    def run(self, seconds: float, each=None) -> list:
        """Step for ``seconds``; ``each()`` (e.g. a setpoint stream) runs before every step
        and its non-None results are collected."""
        out = []
        for _ in range(round(seconds / DT)):
            if each is not None:
                r = each()
                if r is not None:
                    out.append(r)
            self.step()
        return out

    def run_until(self, cond, timeout: float, each=None) -> float:
        end = self.t + timeout
        while self.t < end:
            if cond():
                return self.t
            if each is not None:
                each()
            self.step()
        raise AssertionError(f"condition not met within {timeout} s")

    def said(self, fragment: str) -> list[tuple[float, int, str]]:
        return [x for x in self.texts if fragment in x[2]]

    def euler(self) -> tuple[float, float, float]:
        return euler_of(self.veh.quaternion)

    def attitude_sp(self, q, thrust: float, mask: int = MASK_ATTITUDE, yaw_rate: float = 0.0):
        return self.ap.setpoint_attitude(self.t, mask, q, (0.0, 0.0, yaw_rate), thrust)

    def velocity_sp(self, vel, yaw: float = 0.0, acc=(0.0, 0.0, 0.0), mask=MASK_VELOCITY):
        return self.ap.setpoint_local_ned(self.t, 1, mask, (0.0,) * 3, vel, acc, yaw, 0.0)

    def enter_offboard(self, send) -> None:
        """Stream ``send`` for 0.5 s, then switch to OFFBOARD (asserting it is accepted)."""
        self.run(0.5, send)
        send()
        assert self.ap.command_set_mode(self.t, 6, 0) == ACCEPTED
        assert self.ap.mode is Px4Mode.OFFBOARD


def step_response(samples: list[tuple[float, float]], final: float):
    """(10-90 % rise time, overshoot in % of the step) of a response starting at 0."""
    t10 = next(t for t, v in samples if v >= 0.1 * final)
    t90 = next(t for t, v in samples if v >= 0.9 * final)
    peak = max(v for _, v in samples)
    return t90 - t10, 100.0 * (peak - final) / final


# ---------------------------------------------------------------- modes and params


def test_px4_custom_mode_encoding_matches_real_px4() -> None:
    # values seen on a real PX4
    assert Px4Mode.OFFBOARD.custom_mode == 393216
    assert Px4Mode.POSCTL.custom_mode == 196608
    assert Px4Mode.AUTO_LOITER.custom_mode == 50593792
    assert Px4Mode.AUTO_LAND.custom_mode == 100925440
    assert Px4Mode.AUTO_TAKEOFF.custom_mode == 33816576
    for mode in Px4Mode:
        assert decode_custom_mode(mode.custom_mode) == mode.value
        assert Px4Mode.from_main_sub(*mode.value) is mode
    assert custom_mode(4, 3) == 50593792
    assert Px4Mode.from_main_sub(4, 0) is None
    assert Px4Mode.from_main_sub(9, 0) is None


def test_default_params_are_typed_and_valid() -> None:
    for name, (value, kind) in DEFAULT_PARAMS.items():
        assert kind in ("REAL32", "INT32")
        assert validate_param(name, value) is None, name
    assert DEFAULT_PARAMS["COM_OF_LOSS_T"] == (1.0, "REAL32")
    assert DEFAULT_PARAMS["COM_OBL_RC_ACT"][1] == "INT32"


@pytest.mark.parametrize(
    ("name", "value", "fragment"),
    [
        ("COM_OBL_RC_ACT", 1, "only 0"),
        ("COM_OBL_RC_ACT", 4.5, "integer"),
        ("COM_OF_LOSS_T", -1.0, "COM_OF_LOSS_T"),
        ("MPC_XY_VEL_MAX", NAN, "finite"),
        ("MPC_Z_VEL_MAX_UP", 100.0, "MPC_Z_VEL_MAX_UP"),
        ("NO_SUCH_PARAM", 1.0, "unknown"),
    ],
)
def test_validate_param_gives_the_reason(name: str, value: float, fragment: str) -> None:
    reason = validate_param(name, value)
    assert reason is not None and fragment in reason


@pytest.mark.parametrize("action", [0, 4, 5])
def test_every_supported_offboard_loss_action_validates(action: int) -> None:
    assert validate_param("COM_OBL_RC_ACT", action) is None


# ---------------------------------------------------------------- mixer


def test_mixer_produces_the_commanded_torques_on_the_vehicle_geometry() -> None:
    vc = VehicleConfig()
    rows = wrench_rows(quad_x(vc.arm_length_m), vc.rotor_torque_coeff_m)
    a = vc.arm_length_m / math.sqrt(2.0)
    u = (0.5, 0.1, -0.2, 0.05)  # thrust, roll, pitch, yaw (normalized)
    f = [c * vc.rotor_thrust_max_n for c in mix(*u)]
    wrench = [math.fsum(r * fi for r, fi in zip(row, f, strict=True)) for row in rows]
    fmax = vc.rotor_thrust_max_n
    assert wrench[0] == pytest.approx(4 * u[0] * fmax)
    assert wrench[1] == pytest.approx(2 * a * fmax * u[1])
    assert wrench[2] == pytest.approx(2 * a * fmax * u[2])
    assert wrench[3] == pytest.approx(2 * vc.rotor_torque_coeff_m * fmax * u[3])


def test_mixer_saturation_keeps_roll_pitch_and_gives_up_yaw_first() -> None:
    m = mix(0.95, 0.4, 0.0, 0.0)  # roll needs +-0.2: the collective is lowered to fit
    assert max(m) == pytest.approx(1.0) and min(m) >= 0.0
    assert m[1] - m[0] == pytest.approx(0.4)  # roll differential intact
    m = mix(0.5, 0.8, 0.0, 1.0)  # roll uses 0.1..0.9: yaw only gets the remaining room
    assert all(0.0 <= c <= 1.0 for c in m)
    assert m[1] - m[0] == pytest.approx(0.8)
    assert 0.0 < (m[0] + m[1] - m[2] - m[3]) / 2 < 1.0
    assert mix(0.0, 0.0, 0.0, 0.0) == (0.0, 0.0, 0.0, 0.0)


# ---------------------------------------------------------------- attitude and velocity loops


@pytest.mark.parametrize("rate_hz", [250.0, 100.0])
@pytest.mark.parametrize("axis", [0, 1])
def test_roll_and_pitch_steps_of_10_deg_settle_fast_and_damped(axis: int, rate_hz: float) -> None:
    ap_cfg = dataclasses.replace(AutopilotConfig(), control_rate_hz=rate_hz)
    f = Flight(ap_cfg=ap_cfg)
    step = math.radians(10.0)
    angles = [0.0, 0.0, 0.0]
    angles[axis] = step
    q = from_euler(*angles)
    thrust = f.hover / math.cos(step)
    f.enter_offboard(lambda: f.attitude_sp((1.0, 0.0, 0.0, 0.0), f.hover))
    t0 = f.t
    samples = f.run(1.0, lambda: (f.attitude_sp(q, thrust), (f.t - t0, f.euler()[axis]))[1])
    rise, overshoot = step_response(samples, step)
    assert rise < 0.15
    assert overshoot < 10.0
    assert f.euler()[axis] == pytest.approx(step, abs=math.radians(0.3))
    other = 1 - axis
    assert max(abs(e[other]) for _, e in [(0, f.euler())]) < math.radians(0.5)


def test_yaw_step_of_30_deg_settles() -> None:
    f = Flight()
    step = math.radians(30.0)
    q = from_euler(0.0, 0.0, step)
    f.enter_offboard(lambda: f.attitude_sp((1.0, 0.0, 0.0, 0.0), f.hover))
    t0 = f.t
    samples = f.run(3.0, lambda: (f.attitude_sp(q, f.hover), (f.t - t0, f.euler()[2]))[1])
    rise, overshoot = step_response(samples, step)
    assert rise < 0.7
    assert overshoot < 15.0
    assert f.euler()[2] == pytest.approx(step, abs=math.radians(1.0))
    # the tilt stays small while turning
    assert max(abs(f.euler()[0]), abs(f.euler()[1])) < math.radians(1.0)


def test_attitude_with_yaw_rate_feed_forward_turns_at_that_rate() -> None:
    f = Flight()
    rate = 0.3

    def send():
        yaw = f.euler()[2]
        f.attitude_sp(from_euler(0.0, 0.0, yaw), f.hover, MASK_ATTITUDE_YAW_RATE, rate)

    f.enter_offboard(send)
    f.run(1.0, send)
    yaw0, t0 = f.euler()[2], f.t
    f.run(2.0, send)
    measured = math.remainder(f.euler()[2] - yaw0, 2 * math.pi) / (f.t - t0)
    assert measured == pytest.approx(rate, rel=0.05)


def test_velocity_with_yaw_rate_turns_at_that_rate_while_tracking() -> None:
    """The companion's velocity mode: NED velocity + acceleration + yaw rate (docs/model.md 5)."""
    f = Flight()

    def send():
        f.ap.setpoint_local_ned(
            f.t, 1, MASK_VEL_ACC_YAW_RATE, (0.0,) * 3, (0.3, -0.2, 0.0), (0.0,) * 3, 0.0, 0.3
        )

    f.enter_offboard(send)
    f.run(2.0, send)
    yaw0, t0 = f.euler()[2], f.t
    f.run(3.0, send)
    rate = math.remainder(f.euler()[2] - yaw0, 2 * math.pi) / (f.t - t0)
    assert rate == pytest.approx(0.3, rel=0.03)
    assert f.veh.velocity_ned[:2] == pytest.approx((0.3, -0.2), abs=0.03)
    assert math.isnan(f.ap.position_target[3]) and f.ap.position_target[4] == 0.3


def test_velocity_step_of_1_m_s_settles_without_big_overshoot() -> None:
    f = Flight()
    f.enter_offboard(lambda: f.velocity_sp((0.0, 0.0, 0.0)))
    t0 = f.t
    samples = f.run(
        8.0, lambda: (f.velocity_sp((1.0, 0.0, 0.0)), (f.t - t0, f.veh.velocity_ned[0]))[1]
    )
    z = [f.veh.position_ned[2]]
    rise, overshoot = step_response(samples, 1.0)
    assert overshoot < 20.0
    assert rise < 1.5
    late = [v for t, v in samples if t > 6.0]
    assert all(abs(v - 1.0) < 0.05 for v in late)
    assert abs(z[0] + 3.0) < 0.05
    assert abs(f.veh.velocity_ned[1]) < 0.01


def test_vertical_velocity_step_tracks() -> None:
    f = Flight(position=(0.0, 0.0, -10.0))
    f.enter_offboard(lambda: f.velocity_sp((0.0, 0.0, 0.0)))
    f.run(4.0, lambda: f.velocity_sp((0.0, 0.0, -1.0)))
    assert f.veh.velocity_ned[2] == pytest.approx(-1.0, abs=0.05)


def test_acceleration_feed_forward_is_followed_with_only_the_inner_loop_lag() -> None:
    """Velocity + acceleration setpoints as the companion sends them (docs/model.md section 5):
    the vehicle's acceleration follows the commanded one, delayed only by attitude dynamics."""
    w = 2.0 * math.pi / 4.0
    amp = 0.8  # m/s^2

    def run(with_ff: bool):
        f = Flight()
        f.enter_offboard(lambda: f.velocity_sp((0.0, 0.0, 0.0), mask=MASK_VEL_ACC_YAW_RATE))
        t0 = f.t
        log = []

        def send():
            s = f.t - t0
            acc = (amp * math.sin(w * s), 0.0, 0.0) if with_ff else (0.0, 0.0, 0.0)
            vel = (amp / w * (1.0 - math.cos(w * s)), 0.0, 0.0)
            f.velocity_sp(vel, acc=acc, mask=MASK_VEL_ACC_YAW_RATE)
            return (s, f.veh.velocity_ned[0], vel[0])

        prev_v = f.veh.velocity_ned[0]
        for _ in range(round(8.0 / DT)):
            s, v, v_cmd = send()
            f.step()
            a = (f.veh.velocity_ned[0] - prev_v) / DT
            prev_v = f.veh.velocity_ned[0]
            log.append((s, a, v, v_cmd))
        return log

    log = run(True)
    late = [x for x in log if x[0] > 2.0]

    def misfit(delay: float) -> float:
        return math.fsum((a - amp * math.sin(w * (s - delay))) ** 2 for s, a, _, _ in late)

    best = min((k * 0.01 for k in range(0, 40)), key=misfit)
    assert best <= 0.12  # the inner loops' lag, not the velocity loop's
    rms = math.sqrt(misfit(best) / len(late))
    assert rms < 0.1 * amp
    v_err_ff = max(abs(v - vc) for s, _, v, vc in late)
    v_err_no_ff = max(abs(v - vc) for s, _, v, vc in run(False) if s > 2.0)
    assert v_err_ff < 0.15 * amp  # = amplitude x inner-loop lag
    assert v_err_ff < 0.3 * v_err_no_ff


def test_position_hold_under_the_paper_disturbance_stays_within_3_cm() -> None:
    dist = DisturbanceConfig(type="bounded_random", w_bar=0.015, hold_s=0.5, seed=7)
    f = Flight(position=(-1.0, -0.6, -3.0), yaw=-0.174, disturbance=dist)
    worst = max(f.run(30.0, lambda: math.dist(f.veh.position_ned, (-1.0, -0.6, -3.0))))
    assert worst < 0.03
    assert f.ap.mode is Px4Mode.AUTO_LOITER


def test_position_setpoint_is_reached() -> None:
    f = Flight()
    target = (2.0, -1.0, -4.0)

    def send():
        f.ap.setpoint_local_ned(f.t, 1, MASK_POSITION, target, (0.0,) * 3, (0.0,) * 3, 0.0, 0.0)

    f.enter_offboard(send)
    f.run(10.0, send)
    assert math.dist(f.veh.position_ned, target) < 0.05


# ---------------------------------------------------------------- arming, takeoff, land


def test_takeoff_with_nan_altitude_climbs_to_mis_takeoff_alt_then_holds() -> None:
    f = Flight(airborne=False, position=(0.0, 0.0, 0.0), params={"MIS_TAKEOFF_ALT": 3.0})
    assert f.ap.landed_state == 1
    f.run(0.2)
    assert f.ap.command_arm(f.t, True, False) == ACCEPTED
    assert f.ap.armed
    assert f.ap.command_takeoff(f.t, NAN, 0.0) == ACCEPTED
    assert f.ap.mode is Px4Mode.AUTO_TAKEOFF
    f.run(1.0)
    assert f.ap.landed_state == 3  # TAKEOFF
    climb = min(f.run(6.0, lambda: f.veh.velocity_ned[2]))
    assert -climb <= DEFAULT_PARAMS["MPC_TKO_SPEED"][0] * 1.1
    assert f.ap.mode is Px4Mode.AUTO_LOITER
    assert f.ap.landed_state == 2  # IN_AIR
    f.run(3.0)
    assert f.veh.position_ned[2] == pytest.approx(-3.0, abs=0.05)


def test_takeoff_altitude_is_amsl_relative_to_home() -> None:
    f = Flight(airborne=False, position=(0.0, 0.0, 0.0))
    f.run(0.1)
    f.ap.command_arm(f.t, True, False)
    assert f.ap.command_takeoff(f.t, 502.0, 500.0) == ACCEPTED
    f.run(8.0)
    assert f.veh.position_ned[2] == pytest.approx(-2.0, abs=0.05)
    assert f.ap.command_takeoff(f.t, 500.2, 500.0) == DENIED
    assert f.said("Takeoff denied")


def test_land_descends_at_land_speed_detects_landing_and_disarms() -> None:
    f = Flight(position=(1.0, 1.0, -4.0))
    assert f.ap.command_land(f.t) == ACCEPTED
    assert f.ap.mode is Px4Mode.AUTO_LAND
    f.run(2.0)
    assert f.ap.landed_state == 4  # LANDING
    assert f.veh.velocity_ned[2] == pytest.approx(DEFAULT_PARAMS["MPC_LAND_SPEED"][0], abs=0.05)
    t_landed = f.run_until(lambda: f.ap.landed_state == 1, 10.0)
    assert f.veh.on_ground
    assert f.said("Landing detected")
    assert math.hypot(f.veh.position_ned[0] - 1.0, f.veh.position_ned[1] - 1.0) < 0.1
    assert f.ap.armed
    t_disarm = f.run_until(lambda: not f.ap.armed, 5.0)
    assert t_disarm - t_landed == pytest.approx(DEFAULT_PARAMS["COM_DISARM_LAND"][0], abs=0.02)
    assert f.said("Disarmed by landing")
    f.run(1.0)
    assert f.veh.on_ground and f.veh.rotor_thrust_n == pytest.approx((0.0,) * 4, abs=1e-6)


def test_arming_is_refused_in_the_air_unless_forced() -> None:
    f = Flight(position=(0.0, 0.0, -20.0))
    assert f.ap.command_arm(f.t, False, False) == TEMPORARILY_REJECTED
    assert f.said("Disarming denied")
    assert f.ap.armed
    assert f.ap.command_arm(f.t, False, True) == ACCEPTED  # forced: motors off in the air
    f.run(0.3)
    assert f.veh.velocity_ned[2] > 1.0  # falling
    assert f.ap.command_arm(f.t, True, False) == TEMPORARILY_REJECTED
    assert f.said("Arming denied")
    assert not f.ap.armed
    assert f.ap.command_arm(f.t, True, True) == ACCEPTED
    assert f.ap.armed


def test_arming_on_the_ground_without_takeoff_auto_disarms() -> None:
    f = Flight(airborne=False, position=(0.0, 0.0, 0.0), params={"COM_DISARM_PRFLT": 3.0})
    assert f.ap.command_arm(f.t, True, False) == ACCEPTED
    f.run(1.0)
    assert f.ap.armed and f.veh.on_ground  # idles on the ground
    t = f.run_until(lambda: not f.ap.armed, 3.0)
    assert t == pytest.approx(3.0, abs=0.02)
    assert f.said("preflight")


def test_hold_and_posctl_hold_position() -> None:
    f = Flight()
    f.enter_offboard(lambda: f.velocity_sp((1.0, 0.0, 0.0)))
    f.run(4.0, lambda: f.velocity_sp((1.0, 0.0, 0.0)))
    assert f.ap.command_hold(f.t) == ACCEPTED
    assert f.ap.mode is Px4Mode.AUTO_LOITER
    f.run(6.0)
    x_hold = f.veh.position_ned[0]
    f.run(3.0)
    assert abs(f.veh.position_ned[0] - x_hold) < 0.01
    assert math.hypot(*f.veh.velocity_ned[:2]) < 0.02
    assert f.ap.command_set_mode(f.t, 3, 0) == ACCEPTED
    assert f.ap.mode is Px4Mode.POSCTL
    f.run(3.0)
    assert abs(f.veh.position_ned[0] - x_hold) < 0.03


def test_unsupported_modes_are_denied() -> None:
    f = Flight()
    assert f.ap.command_set_mode(f.t, 1, 0) == DENIED  # MANUAL: no RC
    assert f.ap.command_set_mode(f.t, 4, 4) == DENIED  # MISSION: none uploaded
    assert f.ap.command_set_mode(f.t, 4, 0) == DENIED  # not a mode
    assert f.ap.mode is Px4Mode.AUTO_LOITER


def test_rtl_returns_home_and_lands() -> None:
    f = Flight(airborne=False, position=(0.0, 0.0, 0.0))
    f.run(0.1)
    f.ap.command_arm(f.t, True, False)
    f.ap.command_takeoff(f.t, NAN, 0.0)
    f.run(4.0)
    f.enter_offboard(lambda: f.velocity_sp((1.0, 0.0, 0.0)))
    f.run(3.0, lambda: f.velocity_sp((1.0, 0.0, 0.0)))
    assert f.ap.command_set_mode(f.t, 4, 5) == ACCEPTED
    f.run_until(lambda: not f.ap.armed, 30.0)
    assert math.hypot(*f.veh.position_ned[:2]) < 0.1
    assert f.veh.on_ground
    assert f.said("Disarmed by landing")


# ---------------------------------------------------------------- offboard


def test_offboard_is_refused_without_a_setpoint_stream() -> None:
    f = Flight()
    assert f.ap.command_set_mode(f.t, 6, 0) == TEMPORARILY_REJECTED
    assert f.said("Offboard")
    assert f.ap.mode is Px4Mode.AUTO_LOITER
    # one setpoint, then silence: stale after 0.5 s
    f.velocity_sp((0.0, 0.0, 0.0))
    f.run(0.6)
    assert f.ap.command_set_mode(f.t, 6, 0) == TEMPORARILY_REJECTED
    # a fresh stream is accepted
    f.enter_offboard(lambda: f.velocity_sp((0.0, 0.0, 0.0)))


@pytest.mark.parametrize(
    ("action", "mode"),
    [(5, Px4Mode.AUTO_LOITER), (0, Px4Mode.POSCTL), (4, Px4Mode.AUTO_LAND)],
)
def test_offboard_loss_failsafe_fires_com_of_loss_t_after_the_last_setpoint(action, mode) -> None:
    f = Flight(params={"COM_OBL_RC_ACT": action})
    f.enter_offboard(lambda: f.velocity_sp((0.5, 0.0, 0.0)))
    f.run(1.0, lambda: f.velocity_sp((0.5, 0.0, 0.0)))
    t_last = f.t
    f.velocity_sp((0.5, 0.0, 0.0))
    t_switch = f.run_until(lambda: f.ap.mode is not Px4Mode.OFFBOARD, 3.0)
    # first update after COM_OF_LOSS_T has elapsed: within one physics step
    assert 1.0 < t_switch - t_last <= 1.0 + 2 * DT
    assert f.ap.mode is mode
    ((t_text, severity, _),) = f.said("Failsafe activated")
    assert severity <= 2 and t_text == pytest.approx(t_switch, abs=2 * DT)
    if mode is not Px4Mode.AUTO_LAND:
        f.run(3.0)
        stop = f.veh.position_ned
        f.run(3.0)
        assert math.dist(f.veh.position_ned, stop) < 0.03  # holds where it stopped
        assert f.veh.position_ned[2] == pytest.approx(-3.0, abs=0.05)
    else:
        f.run(1.5)
        assert f.veh.velocity_ned[2] > 0.5


def test_offboard_loss_timeout_follows_the_parameter() -> None:
    f = Flight(params={"COM_OF_LOSS_T": 2.0})
    f.enter_offboard(lambda: f.velocity_sp((0.0, 0.0, 0.0)))
    t_last = f.t
    f.velocity_sp((0.0, 0.0, 0.0))
    f.run(1.9)
    assert f.ap.mode is Px4Mode.OFFBOARD
    t_switch = f.run_until(lambda: f.ap.mode is not Px4Mode.OFFBOARD, 1.0)
    assert 2.0 < t_switch - t_last <= 2.0 + 2 * DT


def test_attitude_thrust_is_linear_in_collective_thrust_as_the_companion_assumes() -> None:
    """docs/model.md section 5: thrust = hover_throttle * (T/m) / g. Tilted at that thrust, the
    vehicle holds altitude and accelerates by g tan(tilt) horizontally."""
    no_drag = dataclasses.replace(
        VehicleConfig(), linear_drag_n_s_m=(0.0, 0.0, 0.0), drag_cd_area_m2=(0.0, 0.0, 0.0)
    )
    f = Flight(position=(0.0, 0.0, -20.0), vehicle=no_drag)
    roll, pitch = math.radians(5.0), math.radians(-3.0)
    q = from_euler(roll, pitch, 0.0)
    thrust = f.hover / (math.cos(roll) * math.cos(pitch))
    f.enter_offboard(lambda: f.attitude_sp(q, thrust))
    f.run(1.0, lambda: f.attitude_sp(q, thrust))
    v0, t0 = f.veh.velocity_ned, f.t
    f.run(2.0, lambda: f.attitude_sp(q, thrust))
    accel = [(v - w) / (f.t - t0) for v, w in zip(f.veh.velocity_ned, v0, strict=True)]
    # R = Rz Ry(pitch) Rx(roll): thrust direction -R e3, with T/m = g / (cos roll cos pitch)
    assert accel[0] == pytest.approx(-G * math.tan(pitch), rel=0.05)
    assert accel[1] == pytest.approx(G * math.tan(roll) / math.cos(pitch), rel=0.05)
    assert abs(f.veh.velocity_ned[2]) < 0.05


def test_the_last_setpoint_type_decides_the_loops() -> None:
    f = Flight()
    f.enter_offboard(lambda: f.velocity_sp((1.0, 0.0, 0.0)))
    f.run(3.0, lambda: f.velocity_sp((1.0, 0.0, 0.0)))
    assert f.veh.velocity_ned[0] == pytest.approx(1.0, abs=0.1)
    q = from_euler(math.radians(5.0), 0.0, 0.0)
    f.run(1.0, lambda: f.attitude_sp(q, f.hover / math.cos(math.radians(5.0))))
    assert f.euler()[0] == pytest.approx(math.radians(5.0), abs=math.radians(0.3))
    assert f.ap.attitude_target[0] == q
    assert f.veh.velocity_ned[1] > 0.3  # rolled right: flies east
    f.run(6.0, lambda: f.velocity_sp((0.0, 0.0, 0.0)))
    assert math.hypot(*f.veh.velocity_ned) < 0.1


def test_switching_from_attitude_back_to_velocity_setpoints_has_no_jolt() -> None:
    f = Flight()
    f.enter_offboard(lambda: f.velocity_sp((1.0, 0.0, 0.0)))
    f.run(3.0, lambda: f.velocity_sp((1.0, 0.0, 0.0)))
    q = from_euler(math.radians(5.0), 0.0, 0.0)
    f.run(2.0, lambda: f.attitude_sp(q, f.hover / math.cos(math.radians(5.0))))
    # hold the current velocity: the tilt may only relax from the 5 deg it has
    tilts = f.run(1.0, lambda: (f.velocity_sp(f.veh.velocity_ned), math.hypot(*f.euler()[:2]))[1])
    assert max(tilts) < math.radians(5.3)


def test_body_rate_setpoints_fly_rates() -> None:
    f = Flight()
    mask = 128  # attitude ignored, rates and thrust used
    send = lambda: f.ap.setpoint_attitude(f.t, mask, (1, 0, 0, 0), (0.0, 0.0, 0.5), f.hover)  # noqa: E731
    f.enter_offboard(send)
    f.run(1.0, send)
    assert f.veh.rates_frd[2] == pytest.approx(0.5, abs=0.02)
    assert abs(f.veh.rates_frd[0]) < 0.02
    q_sp, rates_sp, thrust_sp = f.ap.attitude_target
    assert rates_sp == (0.0, 0.0, 0.5) and thrust_sp == pytest.approx(f.hover)
    assert euler_of(q_sp)[2] == pytest.approx(f.euler()[2], abs=0.01)


def test_body_frame_velocity_is_rotated_by_the_heading() -> None:
    f = Flight(yaw=math.pi / 2)  # facing east

    def send():
        f.ap.setpoint_local_ned(
            f.t, 8, MASK_VELOCITY, (0,) * 3, (1.0, 0, 0), (0,) * 3, math.pi / 2, 0
        )

    f.enter_offboard(send)
    f.run(5.0, send)
    vx, vy, _ = f.veh.velocity_ned
    assert vy == pytest.approx(1.0, abs=0.06) and abs(vx) < 0.05


def test_local_offset_position_is_relative_to_the_vehicle() -> None:
    f = Flight(position=(5.0, 5.0, -3.0))
    f.run(0.1)
    assert f.ap.setpoint_local_ned(f.t, 7, MASK_POSITION, (1.0, 0.0, 0.0), (0,) * 3, (0,) * 3, 0, 0)
    assert f.ap.position_target is not None
    f.ap.command_set_mode(f.t, 6, 0)
    f.run(0.3, lambda: None)
    f.run(0.01)
    assert f.ap.position_target[0] == pytest.approx((6.0, 5.0, -3.0))


@pytest.mark.parametrize(
    "call",
    [
        lambda ap, t: ap.setpoint_attitude(t, 7, (NAN, 0, 0, 0), (0, 0, 0), 0.5),
        lambda ap, t: ap.setpoint_attitude(t, 7, (0, 0, 0, 0), (0, 0, 0), 0.5),
        lambda ap, t: ap.setpoint_attitude(t, 7, (1, 0, 0, 0), (0, 0, 0), NAN),
        lambda ap, t: ap.setpoint_attitude(t, 3, (1, 0, 0, 0), (0, 0, NAN), 0.5),
        lambda ap, t: ap.setpoint_attitude(t, 128 | 7, (1, 0, 0, 0), (0, 0, 0), 0.5),
        lambda ap, t: ap.setpoint_local_ned(t, 1, 2503, (0,) * 3, (NAN, 0, 0), (0,) * 3, 0, 0),
        lambda ap, t: ap.setpoint_local_ned(t, 1, 2503, (0,) * 3, (0, 0, 0), (0,) * 3, NAN, 0),
        # a force setpoint: acceleration x used together with the force bit
        lambda ap, t: ap.setpoint_local_ned(t, 1, 2439 | 512, (0,) * 3, (0,) * 3, (0,) * 3, 0, 0),
        lambda ap, t: ap.setpoint_local_ned(t, 3, 2503, (0,) * 3, (0,) * 3, (0,) * 3, 0, 0),
        lambda ap, t: ap.setpoint_local_ned(t, 1, 0x1FF, (0,) * 3, (0,) * 3, (0,) * 3, 0, 0),
    ],
)
def test_bad_setpoints_are_rejected_and_do_not_count_as_a_stream(call) -> None:
    f = Flight()
    assert call(f.ap, f.t) is False
    assert f.ap.command_set_mode(f.t, 6, 0) == TEMPORARILY_REJECTED


def test_nan_in_ignored_fields_is_fine() -> None:
    f = Flight()
    assert f.ap.setpoint_local_ned(f.t, 1, 2503, (NAN,) * 3, (0, 0, 0), (NAN,) * 3, 0.0, NAN)
    assert f.ap.setpoint_attitude(f.t, 7, (1, 0, 0, 0), (NAN, NAN, NAN), 0.5)


def test_nan_setpoint_mid_flight_changes_nothing() -> None:
    clean, dirty = Flight(), Flight()
    for f in (clean, dirty):
        f.enter_offboard(lambda f=f: f.velocity_sp((1.0, 0.0, 0.0)))

    def send_dirty():
        dirty.velocity_sp((1.0, 0.0, 0.0))
        assert not dirty.velocity_sp((NAN, 0.0, 0.0))
        assert not dirty.attitude_sp((NAN, 0.0, 0.0, 0.0), 0.5)

    clean.run(4.0, lambda: clean.velocity_sp((1.0, 0.0, 0.0)))
    dirty.run(4.0, send_dirty)
    assert dirty.veh.position_ned == clean.veh.position_ned
    assert dirty.veh.velocity_ned[0] == pytest.approx(1.0, abs=0.1)


def test_setpoints_beyond_limits_are_clamped() -> None:
    f = Flight(position=(0.0, 0.0, -30.0), params={"MPC_XY_VEL_MAX": 4.0})
    f.enter_offboard(lambda: f.velocity_sp((100.0, 0.0, 0.0)))
    speeds = f.run(8.0, lambda: (f.velocity_sp((100.0, 0.0, 0.0)), f.veh.velocity_ned[0])[1])
    assert max(speeds) < 4.0 * 1.1
    assert max(speeds) > 3.5
    # an attitude of 80 deg is flown at the tilt limit, a thrust of 5 at the thrust limit
    q = from_euler(math.radians(80.0), 0.0, 0.0)
    tilts = f.run(1.0, lambda: (f.attitude_sp(q, 5.0), abs(f.euler()[0]))[1])
    cfg = AutopilotConfig()
    assert max(tilts) < cfg.tilt_max_rad + math.radians(3.0)
    assert f.ap.attitude_target[2] == cfg.thrust_max


def test_huge_acceleration_feed_forward_is_flown_at_the_tilt_limit_keeping_altitude() -> None:
    f = Flight(position=(0.0, 0.0, -30.0))
    send = lambda: f.velocity_sp((0.0, 0.0, 0.0), acc=(100.0, 0.0, 0.0), mask=1031)  # noqa: E731
    f.enter_offboard(send)
    tilts = f.run(2.0, lambda: (send(), math.hypot(*f.euler()[:2]))[1])
    assert max(tilts) < AutopilotConfig().tilt_max_rad + math.radians(3.0)
    assert max(tilts) > AutopilotConfig().tilt_max_rad - math.radians(3.0)
    assert f.veh.position_ned[2] == pytest.approx(-30.0, abs=0.3)
    assert f.veh.velocity_ned[0] > 10.0


def test_telemetry_targets_follow_the_mode() -> None:
    f = Flight(position=(1.0, 2.0, -3.0), yaw=0.5)
    f.run(0.1)
    pos, vel, acc, yaw, yaw_rate = f.ap.position_target
    assert pos == pytest.approx((1.0, 2.0, -3.0))
    assert all(math.isnan(c) for c in vel + acc)
    assert yaw == pytest.approx(0.5)
    assert math.isnan(yaw_rate)
    q, rates, thrust = f.ap.attitude_target
    assert max(abs(r) for r in rates) < 0.01
    assert thrust == pytest.approx(f.hover, rel=0.02)
    assert euler_of(q)[2] == pytest.approx(0.5, abs=1e-6)
    assert f.ap.home_ned == (1.0, 2.0, 0.0)
    assert f.ap.custom_mode == Px4Mode.AUTO_LOITER.custom_mode
    assert (f.ap.main_mode, f.ap.sub_mode) == (4, 3)


def test_noisy_sensors_still_fly_a_stable_hold() -> None:
    noise = SensorNoiseConfig(attitude_rad=0.002, rate_rad_s=0.01, velocity_m_s=0.02)
    f = Flight(noise=noise)
    worst = max(f.run(10.0, lambda: math.dist(f.veh.position_ned, (0.0, 0.0, -3.0))))
    assert worst < 0.1


_any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=40, deadline=None)
@given(
    frame=st.sampled_from([0, 1, 7, 8, 9, 12, 13]),
    mask=st.integers(0, 0xFFFF),
    values=st.lists(_any_float, min_size=11, max_size=11),
    att_mask=st.integers(0, 255),
    quat=st.lists(_any_float, min_size=4, max_size=4),
    thrust=_any_float,
)
def test_arbitrary_setpoints_never_break_the_loops(frame, mask, values, att_mask, quat, thrust):
    f = Flight(position=(0.0, 0.0, -50.0))
    f.enter_offboard(lambda: f.velocity_sp((0.0, 0.0, 0.0)))
    pos, vel, acc = tuple(values[0:3]), tuple(values[3:6]), tuple(values[6:9])

    def send():
        f.ap.setpoint_local_ned(f.t, frame, mask, pos, vel, acc, values[9], values[10])
        f.ap.setpoint_attitude(f.t, att_mask, tuple(quat), tuple(values[0:3]), thrust)
        m = f.ap.update(f.t, f.est)
        assert all(0.0 <= c <= 1.0 for c in m)  # never NaN, never out of range

    f.run(0.5, send)
    q, rates, thr = f.ap.attitude_target
    assert all(math.isfinite(c) for c in (*q, *rates, thr))
    cfg = AutopilotConfig()
    assert cfg.thrust_min <= thr <= cfg.thrust_max


# ---------------------------------------------------------------- offboard decoding (pure)


def _local(frame, mask, pos=(0.0,) * 3, vel=(0.0,) * 3, acc=(0.0,) * 3, yaw=0.0, yaw_rate=0.0):
    return decode_local_ned(
        frame, mask, pos, vel, acc, yaw, yaw_rate, (10.0, 20.0, -3.0), math.pi / 2, 3.5
    )


def test_decode_frames_offset_and_rotate_as_px4() -> None:
    local = _local(1, MASK_POSITION, pos=(1.0, 2.0, -5.0))
    assert local.pos == (1.0, 2.0, -5.0) and all(math.isnan(c) for c in local.vel + local.acc)
    offset = _local(7, MASK_POSITION, pos=(1.0, 2.0, -1.0))
    assert offset.pos == pytest.approx((11.0, 22.0, -4.0))
    body = _local(9, MASK_POSITION, pos=(1.0, 0.0, 0.0))  # 1 m ahead, facing east
    assert body.pos == pytest.approx((10.0, 21.0, -3.0))
    for frame in (8, 12):
        vel = _local(frame, MASK_VELOCITY, vel=(2.0, 1.0, 0.5)).vel
        assert vel == pytest.approx((-1.0, 2.0, 0.5))
    assert _local(8, MASK_VELOCITY | 16, vel=(2.0, 1.0, 0.5)) is None  # half a vector
    assert _local(1, MASK_VELOCITY, yaw=0.7).yaw == 0.7  # absolute in every frame
    assert _local(1, MASK_VEL_ACC_YAW_RATE, yaw_rate=9.0).yaw_rate == 3.5  # clamped
    no_estimate = (None, 0.0, 1.0)
    assert (
        decode_local_ned(7, MASK_POSITION, (1, 0, 0), (0,) * 3, (0,) * 3, 0, 0, *no_estimate)
        is None
    )
    assert (
        decode_local_ned(1, MASK_VELOCITY, (0,) * 3, (0, 0), (0,) * 3, 0, 0, *no_estimate) is None
    )


def test_decode_attitude_target_masks() -> None:
    args = ((0.05, 1.0), (3.8, 3.8, 3.5), 0.79)
    q = from_euler(0.1, 0.0, 0.3)
    sp = decode_attitude_target(7, tuple(2 * c for c in q), (9.0, 9.0, 9.0), 0.6, *args)
    assert sp.q == pytest.approx(q) and sp.yaw_rate_ff == 0.0 and sp.thrust == 0.6
    sp = decode_attitude_target(3, q, (9.0, 9.0, 0.2), 0.6, *args)
    assert sp.yaw_rate_ff == 0.2
    sp = decode_attitude_target(128 | 64, q, (9.0, -1.0, 0.2), NAN, *args)
    assert sp.q is None and sp.rates == (3.8, -1.0, 0.2) and sp.thrust is None
    sp = decode_attitude_target(7, q, (0, 0, 0), 7.0, *args)
    assert sp.thrust == 1.0
    assert decode_attitude_target(7, q[:3], (0, 0, 0), 0.5, *args) is None


def test_parameter_changes_take_effect_in_flight() -> None:
    f = Flight(position=(0.0, 0.0, -30.0))
    send = lambda: f.velocity_sp((8.0, 0.0, 0.0))  # noqa: E731
    f.enter_offboard(send)
    f.run(5.0, send)
    assert f.veh.velocity_ned[0] > 6.0
    f.params["MPC_XY_VEL_MAX"] = 2.0  # PARAM_SET writes the live store
    f.run(4.0, send)
    late = f.run(4.0, lambda: (send(), f.veh.velocity_ned[0])[1])
    # PX4's velocity PI (I = 0.4) recovers the undershoot of the 6 m/s braking slowly
    assert all(1.6 < v < 2.05 for v in late)
