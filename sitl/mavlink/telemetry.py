"""Telemetry messages built from the simulated vehicle, and the rate scheduler that sends them.

Every time field is simulation time since boot (``time_boot_ms``, ``time_usec``), so a client
never sees the speed-up. Attitude, rates, position and velocity are the autopilot's estimate
(sitl.vehicle.estimator: the truth with an estimator's errors and the sensors' noise), every
message built from the same one so they agree; only SIM_STATE and HIL_STATE_QUATERNION (the
display link's, as PX4 SIH sends it) carry the truth.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink

from sitl.autopilot.quat import euler_of

EARTH_RADIUS_M = 6_378_137.0
G_M_S2 = 9.80665  # standard gravity: HIL_STATE_QUATERNION's accelerations are in mG
NAN = float("nan")
UNIX_EPOCH_AT_BOOT_US = 1_767_225_600_000_000  # 2026-01-01T00:00:00Z: SYSTEM_TIME's wall clock

SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)


class WorldView(Protocol):
    """What telemetry reads: the simulation exposes these attributes."""

    t: float
    vehicle: Any  # sitl.vehicle.quadrotor.Quadrotor (truth)
    estimate: Any  # sitl.vehicle.sensors.Estimate (what the autopilot flies on)
    autopilot: Any  # sitl.autopilot.autopilot.Autopilot
    home: HomePosition
    motor_cmd: tuple[float, ...]  # normalized motor commands of the last step (0..1)


@dataclass(frozen=True)
class HomePosition:
    """Geodetic origin of the local NED frame (the ground under the start position)."""

    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL of z = 0


def rotate_to_body(
    q: tuple[float, float, float, float], v: tuple[float, float, float]
) -> tuple[float, float, float]:
    """R(q)^T v: a NED vector expressed in body FRD."""
    w, x, y, z = q
    vx, vy, vz = v
    r00 = 1 - 2 * (y * y + z * z)
    r01 = 2 * (x * y - w * z)
    r02 = 2 * (x * z + w * y)
    r10 = 2 * (x * y + w * z)
    r11 = 1 - 2 * (x * x + z * z)
    r12 = 2 * (y * z - w * x)
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    return (
        r00 * vx + r10 * vy + r20 * vz,
        r01 * vx + r11 * vy + r21 * vz,
        r02 * vx + r12 * vy + r22 * vz,
    )


def ned_to_geodetic(
    home: HomePosition, p: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Flat-earth (lat deg, lon deg, alt m AMSL) of a local NED position (m)."""
    lat = home.lat_deg + math.degrees(p[0] / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(
        p[1] / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg)))
    )
    return lat, lon, home.alt_m - p[2]


def _ms(t: float) -> int:
    return int(t * 1000.0) & 0xFFFFFFFF


def _us(t: float) -> int:
    return int(t * 1e6)


def build_heartbeat(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    ap = w.autopilot
    # A personality other than PX4's (sitl.autopilot.ardupilot) brings its own base_mode flags.
    flags = getattr(ap, "base_mode_flags", None)
    return mav.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR,
        getattr(ap, "mav_autopilot", mavlink.MAV_AUTOPILOT_PX4),
        base_mode(ap.main_mode, ap.armed) if flags is None else flags,
        ap.custom_mode,
        mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY,
    )


def base_mode(main_mode: int, armed: bool) -> int:
    """PX4's base_mode flags for a main mode (measured on PX4 v1.16: POSCTL 209, AUTO 157...)."""
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    if main_mode in (1, 2, 3, 5, 7):  # MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED
        flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    elif main_mode == 4:  # AUTO
        flags |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return flags


def build_attitude(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    e = w.estimate
    roll, pitch, yaw = euler_of(e.q)
    return mav.attitude_encode(_ms(w.t), roll, pitch, yaw, *e.rates_frd)


def build_attitude_quaternion(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    e = w.estimate
    return mav.attitude_quaternion_encode(_ms(w.t), *e.q, *e.rates_frd)


def build_local_position_ned(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    e = w.estimate
    return mav.local_position_ned_encode(_ms(w.t), *e.position_ned, *e.velocity_ned)


def build_odometry(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    e = w.estimate
    v_body = rotate_to_body(e.q, e.velocity_ned)
    return mav.odometry_encode(
        _us(w.t),
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        *e.position_ned,
        list(e.q),
        *v_body,
        *e.rates_frd,
        [NAN] * 21,
        [NAN] * 21,
        0,
        mavlink.MAV_ESTIMATOR_TYPE_NAIVE,
        100,
    )


def build_highres_imu(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    e = w.estimate
    alt = w.home.alt_m - e.position_ned[2]
    pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
    return mav.highres_imu_encode(
        _us(w.t),
        *e.specific_force_frd,
        *e.rates_frd,
        0.21,
        0.01,
        0.42,
        pressure_hpa,
        0.0,
        alt,
        25.0,
        0x1FFF,
        0,
    )


def build_global_position_int(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    e = w.estimate
    lat, lon, alt = ned_to_geodetic(w.home, e.position_ned)
    hdg = math.degrees(euler_of(e.q)[2]) % 360.0
    vn, ve, vd = e.velocity_ned
    return mav.global_position_int_encode(
        _ms(w.t),
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        int(-e.position_ned[2] * 1000),
        int(vn * 100),
        int(ve * 100),
        int(vd * 100),
        int(hdg * 100) % 36000,
    )


def build_gps_raw_int(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    lat, lon, alt = ned_to_geodetic(w.home, w.estimate.position_ned)
    vn, ve, _ = w.estimate.velocity_ned
    return mav.gps_raw_int_encode(
        _us(w.t),
        mavlink.GPS_FIX_TYPE_3D_FIX,
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        80,
        110,
        int(math.hypot(vn, ve) * 100),
        0,
        14,
    )


def build_sys_status(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    return mav.sys_status_encode(SENSORS, SENSORS, SENSORS, 250, 16200, 900, 87, 0, 0, 0, 0, 0, 0)


def build_extended_sys_state(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, w.autopilot.landed_state)


def build_system_time(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    return mav.system_time_encode(UNIX_EPOCH_AT_BOOT_US + _us(w.t), _ms(w.t))


def build_timesync(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    # A request (tc1 = 0): peers answer with their clock, which lets them and us measure offset.
    return mav.timesync_encode(0, int(w.t * 1e9))


def build_home_position(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    hx, hy, hz = w.autopilot.home_ned
    lat, lon, alt = ned_to_geodetic(w.home, (hx, hy, hz))
    return mav.home_position_encode(
        int(lat * 1e7),
        int(lon * 1e7),
        int(alt * 1000),
        hx,
        hy,
        hz,
        [1.0, 0.0, 0.0, 0.0],
        NAN,
        NAN,
        NAN,
        _us(w.t),
    )


def build_attitude_target(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    q, rates, thrust = w.autopilot.attitude_target
    return mav.attitude_target_encode(_ms(w.t), 0, list(q), *rates, thrust)


def build_position_target_local_ned(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    pos, vel, acc, yaw, yaw_rate = w.autopilot.position_target
    return mav.position_target_local_ned_encode(
        _ms(w.t), mavlink.MAV_FRAME_LOCAL_NED, 0, *pos, *vel, *acc, yaw, yaw_rate
    )


def _int16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


def build_hil_state_quaternion(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    """The truth in PX4 SIH's display-link encoding: q body -> NED, rates rad/s FRD, lat/lon
    degE7, alt mm AMSL, velocity cm/s NED, airspeed cm/s (no wind: the ground speed),
    specific force mG FRD. Rounded, not truncated: degE7 is 11 mm of latitude, so a
    receiver is within 5.6 mm (north) and 3.8 mm (east, at 47 deg) of the truth."""
    v = w.vehicle
    lat, lon, alt = ned_to_geodetic(w.home, v.position_ned)
    vn, ve, vd = v.velocity_ned
    speed_cm_s = min(65535, round(100.0 * math.sqrt(vn * vn + ve * ve + vd * vd)))
    ax, ay, az = (_int16(a / G_M_S2 * 1000.0) for a in v.specific_force_frd)
    return mav.hil_state_quaternion_encode(
        0,  # as PX4 (v1.14-1.16) sends it: the time is HIL_ACTUATOR_CONTROLS'
        [float(c) for c in v.quaternion],
        *v.rates_frd,
        round(lat * 1e7),
        round(lon * 1e7),
        round(alt * 1000.0),
        _int16(vn * 100.0),
        _int16(ve * 100.0),
        _int16(vd * 100.0),
        speed_cm_s,
        speed_cm_s,
        ax,
        ay,
        az,
    )


def build_hil_actuator_controls(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    """The motor commands (0..1), as PX4 SIH's display link carries them, with the time
    (us since boot) that its HIL_STATE_QUATERNION leaves out."""
    controls = [float(c) for c in w.motor_cmd][:16]
    controls += [0.0] * (16 - len(controls))
    armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if w.autopilot.armed else 0
    return mav.hil_actuator_controls_encode(_us(w.t), controls, armed, 0)


def build_sim_state(mav: mavlink.MAVLink, w: WorldView) -> mavlink.MAVLink_message:
    """The truth as MAVLink defines SIM_STATE: lat/lon in degrees (float32: 0.4 m steps at 47
    deg) and, exactly, degE7 in lat_int/lon_int (rounded); alt m AMSL, velocity m/s NED.
    ArduPilot's SITL fills the float lat/lon with degE7 instead (docs/camera-follow.md)."""
    v = w.vehicle
    roll, pitch, yaw = euler_of(v.quaternion)
    lat, lon, alt = ned_to_geodetic(w.home, v.position_ned)
    return mav.sim_state_encode(
        *v.quaternion,
        roll,
        pitch,
        yaw,
        *v.specific_force_frd,
        *v.rates_frd,
        lat,
        lon,
        alt,
        0.0,
        0.0,
        *v.velocity_ned,
        round(lat * 1e7),
        round(lon * 1e7),
    )


Builder = Callable[[mavlink.MAVLink, WorldView], mavlink.MAVLink_message]

BUILDERS: dict[str, Builder] = {
    "HEARTBEAT": build_heartbeat,
    "ATTITUDE": build_attitude,
    "ATTITUDE_QUATERNION": build_attitude_quaternion,
    "LOCAL_POSITION_NED": build_local_position_ned,
    "ODOMETRY": build_odometry,
    "HIGHRES_IMU": build_highres_imu,
    "GLOBAL_POSITION_INT": build_global_position_int,
    "GPS_RAW_INT": build_gps_raw_int,
    "SYS_STATUS": build_sys_status,
    "EXTENDED_SYS_STATE": build_extended_sys_state,
    "SYSTEM_TIME": build_system_time,
    "TIMESYNC": build_timesync,
    "HOME_POSITION": build_home_position,
    "ATTITUDE_TARGET": build_attitude_target,
    "POSITION_TARGET_LOCAL_NED": build_position_target_local_ned,
    "SIM_STATE": build_sim_state,
    "HIL_STATE_QUATERNION": build_hil_state_quaternion,
    "HIL_ACTUATOR_CONTROLS": build_hil_actuator_controls,
}

MSG_ID_TO_NAME: dict[int, str] = {
    getattr(mavlink, f"MAVLINK_MSG_ID_{name}"): name for name in BUILDERS
}


class StreamScheduler:
    """Per-link message rates (Hz, sim time); ``due(t)`` yields the names to send now."""

    def __init__(self, rates_hz: dict[str, float]) -> None:
        unknown = sorted(set(rates_hz) - set(BUILDERS))
        if unknown:
            raise ValueError(
                f"no telemetry stream named {unknown[0]} (have: {', '.join(BUILDERS)})"
            )
        self.defaults = dict(rates_hz)
        self.rates = dict(rates_hz)
        self._next: dict[str, float] = {name: 0.0 for name, r in self.rates.items() if r > 0}
        self._earliest = 0.0

    def set_interval(self, name: str, interval_us: float) -> None:
        """SET_MESSAGE_INTERVAL semantics: -1 disables, 0 restores the default, else period."""
        if interval_us < 0:
            rate = 0.0
        elif interval_us == 0:
            rate = self.defaults.get(name, 0.0)
        else:
            rate = 1e6 / interval_us
        self.rates[name] = rate
        if rate > 0:
            self._next[name] = 0.0
        else:
            self._next.pop(name, None)
        self._earliest = 0.0

    def interval_us(self, name: str) -> int:
        rate = self.rates.get(name, 0.0)
        return int(1e6 / rate) if rate > 0 else -1

    def due(self, t: float) -> list[str]:
        if t < self._earliest or not self._next:
            return []
        out = []
        for name, when in self._next.items():
            if t >= when:
                out.append(name)
                period = 1.0 / self.rates[name]
                # Keep the phase; after a stall skip ahead instead of bursting.
                when += period
                self._next[name] = when if when > t else t + period
        self._earliest = min(self._next.values())
        return out
