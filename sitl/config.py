"""The SITL's profile: the ``sitl:`` section of a YAML profile, as typed dataclasses.

Frames: NED for positions/velocities (m, m/s), FRD body = camera frame, angles in rad.
The companion never reads this section; it is the world, not the companion's belief of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import yaml

from sitl.schema import ProfileError, build, check, non_negative, positive


def _is_host_port(text: str) -> bool:
    host, sep, port = text.rpartition(":")
    return bool(sep and host and port.isdigit() and 0 < int(port) < 65536)


@dataclass(frozen=True)
class VehicleConfig:
    """Rigid-body quadrotor of the paper's eq. (1) (docs/model.md section 2), four rotors in X."""

    mass_kg: float = field(default=1.2, metadata=positive())
    inertia_kg_m2: tuple[float, float, float] = (0.013, 0.013, 0.023)
    arm_length_m: float = field(default=0.18, metadata=positive())
    # Max thrust of one rotor (N): hover thrust = m g / (4 max) is the normalized hover throttle.
    rotor_thrust_max_n: float = field(default=5.88, metadata=positive())
    # Yaw reaction torque per newton of rotor thrust (N m / N).
    rotor_torque_coeff_m: float = field(default=0.016, metadata=positive())
    motor_time_constant_s: float = field(default=0.02, metadata=positive())
    # Drag on the velocity relative to the air, v_rel = v - wind (docs/sitl-wind.md), per axis
    # of body FRD. Linear (rotor drag, N per m/s): F = -k v_rel. Quadratic (parasitic drag of
    # the frame): F = -0.5 rho CdA |v_rel| v_rel with CdA in m^2. Together about 0.3 m/s^2 on a
    # 1.2 kg vehicle in a 3 m/s wind; without wind the quadratic term is below 0.005 m/s^2 at
    # the 0.45 m/s of a servoing flight, so flights in calm air barely change.
    linear_drag_n_s_m: tuple[float, float, float] = field(
        default=(0.05, 0.05, 0.08), metadata=check(lambda v: min(v) >= 0, "must be >= 0")
    )
    drag_cd_area_m2: tuple[float, float, float] = field(
        default=(0.04, 0.04, 0.06), metadata=check(lambda v: min(v) >= 0, "must be >= 0")
    )
    air_density_kg_m3: float = field(default=1.225, metadata=positive())
    physics_rate_hz: float = field(
        default=250.0, metadata=check(lambda v: v >= 250, "must be >= 250")
    )


@dataclass(frozen=True)
class AutopilotConfig:
    """Gains and rates of the PX4-like embedded controller (PX4 parameter names in comments)."""

    control_rate_hz: float = field(
        default=250.0, metadata=check(lambda v: v >= 100, "must be >= 100")
    )
    position_rate_hz: float = field(default=50.0, metadata=positive())
    # Tuned on the paper's vehicle (tests/sitl/test_autopilot.py): 10 deg roll step rise
    # 0.14 s, overshoot < 5 %; PX4's defaults (6.5, 0.15) rise in 0.19 s.
    att_p: tuple[float, float, float] = (9.0, 9.0, 2.8)  # MC_ROLL_P, MC_PITCH_P, MC_YAW_P
    rate_p: tuple[float, float, float] = (0.25, 0.25, 0.5)  # MC_*RATE_P, normalized torque
    rate_i: tuple[float, float, float] = (0.2, 0.2, 0.1)  # MC_*RATE_I
    rate_d: tuple[float, float, float] = (0.003, 0.003, 0.0)  # MC_*RATE_D
    rate_max_rad_s: tuple[float, float, float] = (3.8, 3.8, 3.5)  # MC_*RATE_MAX
    vel_p: tuple[float, float, float] = (1.8, 1.8, 4.0)  # MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC
    vel_i: tuple[float, float, float] = (0.4, 0.4, 2.0)  # MPC_XY_VEL_I_ACC, MPC_Z_VEL_I_ACC
    vel_d: tuple[float, float, float] = (0.2, 0.2, 0.0)  # MPC_XY_VEL_D_ACC, MPC_Z_VEL_D_ACC
    pos_p: tuple[float, float, float] = (0.95, 0.95, 1.0)  # MPC_XY_P, MPC_Z_P
    tilt_max_rad: float = field(default=0.79, metadata=positive())  # MPC_TILTMAX_AIR
    thrust_min: float = field(default=0.08, metadata=non_negative())  # MPC_THR_MIN
    thrust_max: float = field(default=1.0, metadata=positive())  # MPC_THR_MAX
    land_speed_m_s: float = field(default=0.7, metadata=positive())  # MPC_LAND_SPEED
    takeoff_speed_m_s: float = field(default=1.5, metadata=positive())  # MPC_TKO_SPEED
    disarm_after_land_s: float = field(default=2.0, metadata=non_negative())  # COM_DISARM_LAND


@dataclass(frozen=True)
class DisturbanceConfig:
    """Acceleration (m/s^2, NED) added to the translational dynamics.

    ``bounded_random`` draws vectors uniformly in the 2-norm ball of radius ``w_bar``, either
    piecewise constant (held ``hold_s``) or Gauss-Markov (time constant ``tau_s``) and then
    projected back into the ball; ``constant`` is a fixed wind; ``gust`` adds sinusoids.
    """

    type: Literal["none", "constant", "bounded_random", "gust"] = "none"
    w_bar: float = field(default=0.015, metadata=non_negative())
    process: Literal["piecewise_constant", "gauss_markov"] = "piecewise_constant"
    hold_s: float = field(default=0.5, metadata=positive())
    tau_s: float = field(default=1.0, metadata=positive())
    constant_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_amplitude_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_period_s: float = field(default=4.0, metadata=positive())
    # A gust event: the acceleration above, scaled, applied between start and start+duration.
    gust_start_s: float | None = None
    gust_duration_s: float = field(default=1.0, metadata=positive())
    seed: int = 0


# Dryden low-altitude turbulence intensities (sigma_u, sigma_v, sigma_w in m/s) at about 50 m
# (Beard & McLain, Small Unmanned Aircraft, table 4.1: light and moderate). The handbook's
# levels scale with the wind at 20 ft, 15 / 30 / 45 kt: severe is three times light.
TURBULENCE_SIGMA_M_S: dict[str, tuple[float, float, float]] = {
    "light": (1.06, 1.06, 0.7),
    "moderate": (2.12, 2.12, 1.4),
    "severe": (3.18, 3.18, 2.1),
}


def _all_positive(v: tuple[float, ...]) -> bool:
    return min(v) > 0


@dataclass(frozen=True)
class WindConfig:
    """The air's velocity (m/s, NED): steady + Dryden turbulence + one 1-cosine gust, summed.

    The vehicle feels it through its drag on v - wind (``vehicle.linear_drag_n_s_m``,
    ``vehicle.drag_cd_area_m2``); docs/sitl-wind.md. Turbulence components are along the
    steady wind's horizontal direction (u; north without one), 90 deg right of it (v) and
    down (w). Dryden's spectra are spatial: the time scales are L / V with V the airspeed
    ``airspeed_m_s``, or, if null, the vehicle's speed through the steady wind, at least
    ``min_airspeed_m_s`` (a hovering vehicle in calm air still sees the turbulence change).
    """

    steady_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: Literal["none", "light", "moderate", "severe", "custom"] = "none"
    # (sigma_u, sigma_v, sigma_w) in m/s, with turbulence: custom only.
    turbulence_sigma_m_s: tuple[float, float, float] | None = field(
        default=None, metadata=check(lambda v: min(v) >= 0, "must be >= 0")
    )
    # Scale lengths (L_u, L_v, L_w) in m; the defaults are the low-altitude ones (about 50 m).
    turbulence_length_m: tuple[float, float, float] = field(
        default=(200.0, 200.0, 50.0), metadata=check(_all_positive, "must be > 0")
    )
    # A fixed airspeed makes the turbulence (and a gust given by length) depend on seed and t
    # only; null: the vehicle's airspeed, so also on the flown path.
    airspeed_m_s: float | None = field(default=None, metadata=positive())
    min_airspeed_m_s: float = field(default=3.0, metadata=positive())
    # One gust: amplitude * (1 - cos(2 pi x)) / 2 for x in [0, 1], the fraction of its duration
    # (s) or of its length (m, crossed at the airspeed above) since gust_start_s.
    gust_amplitude_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_start_s: float | None = field(default=None, metadata=non_negative())
    gust_duration_s: float | None = field(default=None, metadata=positive())
    gust_length_m: float | None = field(default=None, metadata=positive())
    seed: int = 0

    def __post_init__(self) -> None:
        custom = self.turbulence == "custom"
        if custom and self.turbulence_sigma_m_s is None:
            raise ProfileError("turbulence_sigma_m_s", "missing (turbulence: custom)")
        if not custom and self.turbulence_sigma_m_s is not None:
            raise ProfileError(
                "turbulence_sigma_m_s", f"only with turbulence: custom, not {self.turbulence!r}"
            )
        gust = any(c != 0.0 for c in self.gust_amplitude_m_s)
        sized = (self.gust_duration_s is not None) + (self.gust_length_m is not None)
        if gust and self.gust_start_s is None:
            raise ProfileError("gust_start_s", "missing (gust_amplitude_m_s is set)")
        if self.gust_start_s is not None and sized != 1:
            raise ProfileError(
                "gust_duration_s", "give exactly one of gust_duration_s and gust_length_m"
            )
        if self.gust_start_s is None and sized:
            raise ProfileError("gust_start_s", "missing (the gust has a size)")

    @property
    def sigma_m_s(self) -> tuple[float, float, float]:
        """Turbulence intensities (sigma_u, sigma_v, sigma_w) in m/s; zero without turbulence."""
        if self.turbulence == "custom":
            assert self.turbulence_sigma_m_s is not None
            return self.turbulence_sigma_m_s
        return TURBULENCE_SIGMA_M_S.get(self.turbulence, (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class SensorNoiseConfig:
    """White noise on the estimates the autopilot reports (and flies on)."""

    attitude_rad: float = field(default=0.0, metadata=non_negative())
    rate_rad_s: float = field(default=0.0, metadata=non_negative())
    velocity_m_s: float = field(default=0.0, metadata=non_negative())
    position_m: float = field(default=0.0, metadata=non_negative())
    seed: int = 1


@dataclass(frozen=True)
class EstimatorErrors:
    """Magnitudes and time constants of the estimator's slowly varying errors.

    Every error is estimate minus truth. Frames: NED (m, m/s), heading and tilt in rad.
    A Gauss-Markov error has stationary standard deviation ``*_sigma`` and time constant
    ``*_tau_s`` and starts drawn from that distribution: first order (a random walk at short
    time scales) for the GPS-like position, second order (smooth) for the velocity bias and the
    tilt (sitl.vehicle.estimator.GaussMarkov).
    """

    # GPS-like horizontal position wander, per axis (north, east).
    position_sigma_m: float = 0.0
    position_tau_s: float = 20.0
    # Velocity bias (what the vehicle drifts at when the estimate holds still), per axis.
    velocity_bias_sigma_m_s: float = 0.0  # north and east
    velocity_bias_vertical_sigma_m_s: float = 0.0  # down
    velocity_bias_tau_s: float = 20.0
    # Transient after accelerations: e' = -e / tau + gain * a_true (dimensionless gain, m/s
    # of error per m/s of velocity change), so a sustained a (m/s^2) settles at gain tau a.
    # Positive: the estimate runs ahead of the truth while it accelerates; negative: it lags.
    velocity_transient_gain: float = 0.0
    velocity_transient_tau_s: float = 1.0
    # Heading error (rad) grows by gain per rad yawed, with a random sign per manoeuvre (a
    # manoeuvre begins when |yaw rate| rises above the threshold), and decays with tau
    # (magnetometer fusion).
    heading_gain: float = 0.0
    heading_tau_s: float = 30.0
    heading_manoeuvre_rate_rad_s: float = 0.1
    # Roll and pitch (about the heading frame's forward and right axes), each.
    tilt_sigma_rad: float = 0.0
    tilt_tau_s: float = 10.0
    # Baro altitude offset: the estimate this high above the truth (m) at boot (t = 0, when the
    # airborne scenarios start flying too), settling exponentially with tau.
    baro_offset_m: float = 0.0
    baro_tau_s: float = 30.0


# As measured against the truth on this machine: PX4 SIH (quadrotor, EKF2) after yaw
# manoeuvres 0.04-0.15 rad of heading, up to 0.03 rad of tilt, up to 0.4 m/s of velocity in
# transients and 0.1-0.3 m/s standing, about 1 m of drift in 5 s holding zero velocity in
# OFFBOARD, up to 0.3 m of altitude after boot; ArduCopter SITL within 0.02 rad of yaw,
# 0.06 m/s, 0.06 m of altitude and 0.05 m of position.
ESTIMATOR_PRESETS: dict[str, EstimatorErrors] = {
    "px4_sih": EstimatorErrors(
        position_sigma_m=0.15,  # no figure measured: "roughly tracks the truth"
        position_tau_s=30.0,
        velocity_bias_sigma_m_s=0.15,
        velocity_bias_vertical_sigma_m_s=0.05,
        velocity_bias_tau_s=20.0,
        velocity_transient_gain=0.25,
        velocity_transient_tau_s=1.0,
        heading_gain=0.05,
        heading_tau_s=30.0,
        tilt_sigma_rad=0.01,
        tilt_tau_s=10.0,
        # Measured over PX4 SIH boots: the altitude estimate off by up to 0.3 m at takeoff (the
        # 0.5-0.8 m first reported did not recur); settling kept from the first report.
        baro_offset_m=0.3,
        baro_tau_s=35.0,
    ),
    "ardupilot": EstimatorErrors(
        position_sigma_m=0.02,
        position_tau_s=20.0,
        velocity_bias_sigma_m_s=0.02,
        velocity_bias_vertical_sigma_m_s=0.01,
        velocity_bias_tau_s=20.0,
        velocity_transient_gain=0.03,
        velocity_transient_tau_s=1.0,
        heading_gain=0.006,
        heading_tau_s=30.0,
        tilt_sigma_rad=0.003,
        tilt_tau_s=10.0,
        baro_offset_m=0.06,
        baro_tau_s=10.0,
    ),
    "custom": EstimatorErrors(),
}
# ``preset: auto``: the preset of the autopilot personality flown (``sitl --autopilot``).
AUTOPILOT_PRESET = {"px4": "px4_sih", "ardupilot": "ardupilot"}


@dataclass(frozen=True)
class EstimatorConfig:
    """The autopilot's state estimator between the truth and what it flies on and reports.

    ``enabled: false`` is truth plus ``sensor_noise``'s white noise only. Otherwise the errors
    of ``preset`` (:data:`ESTIMATOR_PRESETS`; ``auto`` follows ``sitl --autopilot``; ``custom``
    starts from none) with every key given here overriding it; see :class:`EstimatorErrors`
    for what each one means and its units. The white noise of ``sensor_noise`` comes on top.
    """

    enabled: bool = True
    preset: Literal["auto", "px4_sih", "ardupilot", "custom"] = "auto"
    seed: int = 3
    position_sigma_m: float | None = field(default=None, metadata=non_negative())
    position_tau_s: float | None = field(default=None, metadata=positive())
    velocity_bias_sigma_m_s: float | None = field(default=None, metadata=non_negative())
    velocity_bias_vertical_sigma_m_s: float | None = field(default=None, metadata=non_negative())
    velocity_bias_tau_s: float | None = field(default=None, metadata=positive())
    velocity_transient_gain: float | None = None
    velocity_transient_tau_s: float | None = field(default=None, metadata=positive())
    heading_gain: float | None = field(default=None, metadata=non_negative())
    heading_tau_s: float | None = field(default=None, metadata=positive())
    heading_manoeuvre_rate_rad_s: float | None = field(default=None, metadata=positive())
    tilt_sigma_rad: float | None = field(default=None, metadata=non_negative())
    tilt_tau_s: float | None = field(default=None, metadata=positive())
    baro_offset_m: float | None = None
    baro_tau_s: float | None = field(default=None, metadata=positive())

    def errors(self, autopilot: str = "px4") -> EstimatorErrors:
        """The preset's errors (``auto``: that of ``autopilot``) with this section's keys."""
        name = AUTOPILOT_PRESET[autopilot] if self.preset == "auto" else self.preset
        overrides = {
            f.name: getattr(self, f.name)
            for f in fields(EstimatorErrors)
            if getattr(self, f.name) is not None
        }
        return replace(ESTIMATOR_PRESETS[name], **overrides)


@dataclass(frozen=True)
class TargetConfig:
    """Target points on the ground (NED, m; z = 0 is the ground) drawn as bright discs."""

    points_m: tuple[tuple[float, float, float], ...] = (
        (0.25, 0.2, 0.0),
        (-0.25, 0.2, 0.0),
        (-0.25, -0.2, 0.0),
        (0.25, -0.2, 0.0),
    )
    disc_radius_m: float = field(default=0.03, metadata=positive())
    # A time window (s of simulation time) during which the target is hidden from the camera.
    hidden_from_s: float | None = None
    hidden_for_s: float = field(default=0.0, metadata=non_negative())


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera along body z (docs/model.md section 1), and how its frames leave the SITL.

    Pixel (col, row) = (cx + u / pixel, cy + n / pixel) with u along camera x, n along y,
    and pixel = pixel_size_m * binning. The default principal point is the image centre.
    """

    focal_length_m: float = field(default=2.8e-3, metadata=positive())
    pixel_size_m: float = field(default=1.4e-6, metadata=positive())
    sensor_px: tuple[int, int] = (2592, 1944)
    binning: int = field(default=4, metadata=check(lambda v: v >= 1, "must be >= 1"))
    principal_point_px: tuple[float, float] | None = None  # in binned pixels
    frame_rate_hz: float = field(
        default=10.0, metadata=check(lambda v: 0 < v <= 120, "must be in (0, 120]")
    )
    latency_s: float = field(default=0.0, metadata=non_negative())
    drop_probability: float = field(
        default=0.0, metadata=check(lambda v: 0 <= v < 1, "must be in [0, 1)")
    )
    noise_std: float = field(default=2.0, metadata=non_negative())  # grey levels
    blur_sigma_px: float = field(default=0.0, metadata=non_negative())
    ground_texture: bool = True
    # "raw": 8-bit rows, no compression (docs/frame-protocol.md), as a CSI or V4L2 camera hands
    # a companion its frames: at 648x486 it takes the JPEG encode and the companion's decode
    # (together 1.3 ms cold) off the latency's path for 6 datagrams instead of 1 on loopback.
    encoding: Literal["jpeg", "raw"] = "jpeg"
    # 80, not 90: encode 0.56 against 0.69 ms and the companion's decode 0.53 against 0.84 ms
    # a 648x486 frame (on the latency's path), the same detected centres (0.041 against
    # 0.041 px rms on rendered frames), a 28 instead of 48 KB datagram.
    jpeg_quality: int = field(
        default=80, metadata=check(lambda v: 1 <= v <= 100, "must be in [1, 100]")
    )
    colour: bool = False  # stream BGR JPEG (the grey render in 3 channels); else greyscale
    frame_host: str = "127.0.0.1"
    frame_port: int = field(default=5600, metadata=check(lambda v: 0 < v < 65536, "must be a port"))
    # MPEG-TS over UDP through OpenCV's FFmpeg writer, e.g. "udp://127.0.0.1:5700"; off if null.
    mpegts_url: str | None = None
    seed: int = 2


@dataclass(frozen=True)
class MavlinkConfig:
    """UDP links with PX4's conventions; ``--instance N`` adds N to the system id and to every
    port but ``gcs_remote``'s: every instance's GCS link sends there, as PX4's do."""

    system_id: int = field(default=1, metadata=check(lambda v: 1 <= v <= 250, "must be in 1..250"))
    api_local_port: int = 14580
    api_remote: str = "127.0.0.1:14540"
    gcs_local_port: int = 18570
    gcs_remote: str = "127.0.0.1:14550"
    # Streams (Hz) at PX4-like rates; SET_MESSAGE_INTERVAL changes them at run time.
    rates_hz: dict[str, float] = field(
        default_factory=lambda: {
            "HEARTBEAT": 1.0,
            "ATTITUDE": 50.0,
            "ATTITUDE_QUATERNION": 50.0,
            "HIGHRES_IMU": 50.0,
            "LOCAL_POSITION_NED": 30.0,
            "ODOMETRY": 30.0,
            "GLOBAL_POSITION_INT": 10.0,
            "SYS_STATUS": 5.0,
            "EXTENDED_SYS_STATE": 5.0,
            "SYSTEM_TIME": 1.0,
            "TIMESYNC": 1.0,
            "HOME_POSITION": 0.5,
            "GPS_RAW_INT": 1.0,
            "ATTITUDE_TARGET": 10.0,
            "POSITION_TARGET_LOCAL_NED": 10.0,
            "SIM_STATE": 0.0,
        }
    )
    # The GCS link streams less, like PX4's "normal" mode, plus the ground truth SIM_STATE.
    gcs_rates_hz: dict[str, float] = field(
        default_factory=lambda: {
            "HEARTBEAT": 1.0,
            "ATTITUDE": 10.0,
            "LOCAL_POSITION_NED": 5.0,
            "GLOBAL_POSITION_INT": 5.0,
            "SYS_STATUS": 1.0,
            "EXTENDED_SYS_STATE": 1.0,
            "GPS_RAW_INT": 1.0,
            "HOME_POSITION": 0.5,
            "SIM_STATE": 10.0,
        }
    )
    # A display link as PX4 SIH has one: HIL_STATE_QUATERNION of the truth, from UDP
    # display_local_port + N to display_remote (its port + N), for `sitl camera`
    # (docs/camera-follow.md) or any viewer. 0 Hz: no display link (and no port bound).
    display_rate_hz: float = field(default=25.0, metadata=non_negative())
    display_local_port: int = field(
        default=19450, metadata=check(lambda v: 0 < v < 65536, "must be a port")
    )
    display_remote: str = field(
        default="127.0.0.1:19410", metadata=check(_is_host_port, "must be HOST:PORT")
    )
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 0.0  # AMSL of the ground; NAV_TAKEOFF's param7 is AMSL as in PX4
    # Forward what is not for the autopilot between the links (PX4's MAV_x_FORWARD), so a GCS
    # sees the companion's STATUSTEXT and NAMED_VALUE_FLOAT and can command it.
    forward: bool = True


@dataclass(frozen=True)
class ScenarioConfig:
    """Initial condition: NED position (m), yaw (rad), and whether the vehicle starts flying."""

    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    airborne: bool = False
    # When airborne: the autopilot starts armed, holding this pose in AUTO_LOITER.
    disturbance: DisturbanceConfig | None = None
    wind: WindConfig | None = None  # replaces the sitl: section's wind (docs/sitl-wind.md)


@dataclass(frozen=True)
class SitlConfig:
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    sensor_noise: SensorNoiseConfig = field(default_factory=SensorNoiseConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    # Initial values of the PX4 parameters the SITL implements (PARAM protocol).
    params: dict[str, float] = field(default_factory=dict)
    scenarios: dict[str, ScenarioConfig] = field(
        default_factory=lambda: {"ground": ScenarioConfig()}
    )


def load_sitl_config(path: str | Path) -> SitlConfig:
    """Read the ``sitl:`` section of a YAML profile; raise ProfileError naming the bad key."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ProfileError("<file>", f"cannot read {path}: {exc.strerror}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ProfileError("<file>", f"{path} is not valid YAML: {exc}") from None
    if not isinstance(doc, dict) or "sitl" not in doc:
        raise ProfileError("sitl", f"missing in {path}")
    return build(SitlConfig, doc["sitl"], "sitl")
