"""The pure part of one servo step: telemetry + features -> NMPC state, and NMPC input ->
the setpoint the link streams. Frames: V is the virtual camera (yaw of the vehicle, no
roll/pitch); NED for what the autopilot receives.
"""

from __future__ import annotations

import math

import numpy as np

from companion.control.model import step_numpy
from companion.control.setpoints import attitude_target, rz, velocity_target
from companion.link.setpoints import AttitudeSetpoint, Setpoint, VelocitySetpoint


def state_vector(s: np.ndarray, v_ned: tuple[float, float, float], yaw: float) -> np.ndarray:
    """x = (s1, s2, s3, s4, v^v) with v^v = Rz(psi)^T v^n (m/s, V)."""
    v_v = rz(yaw).T @ np.asarray(v_ned, dtype=float)
    return np.concatenate([np.asarray(s, dtype=float), v_v])


def predict_features(x: np.ndarray, u: np.ndarray, dt_s: float, z_star: float) -> np.ndarray:
    """x with its features s propagated ``dt_s`` seconds (the frame's age) under input ``u``.

    The velocity is left as measured: telemetry is fresher than the frame.
    """
    if dt_s <= 0.0:
        return x
    ahead = step_numpy(x, u, z_star, dt_s, 1)
    return np.concatenate([ahead[:4], x[4:]])


HORIZONTAL = [0, 1, 4, 5]  # s1, s2, vx, vy: what a horizontal acceleration (a tilt) changes
G = 9.8


def measured_accel_v(
    q: tuple[float, float, float, float], yaw: float, thrust_per_mass: float
) -> np.ndarray:
    """h (m/s^2, V) the vehicle's attitude ``q`` produces now at collective ``thrust_per_mass``:
    ``g e3 - Rz(psi)^T R(q) e3 T/m`` (SPEC.md section 4)."""
    w, x, y, z = q
    bz = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    return np.array([0.0, 0.0, G]) - (rz(yaw).T @ bz) * thrust_per_mass


def predict_lagged(
    x: np.ndarray,
    u: np.ndarray,
    h_now: np.ndarray,
    dt_s: float,
    tau_s: float,
    z_star: float,
    vertical_dt_s: float = 0.0,
    steps: int = 8,
) -> np.ndarray:
    """x with its horizontal part (s1, s2, vx, vy) propagated ``dt_s`` seconds while the
    horizontal acceleration relaxes from the measured ``h_now`` to the commanded ``u[:2]`` with
    time constant ``tau_s``: a new tilt takes the attitude loop that long, so this is where the
    vehicle will be when a new command starts to act. The vertical acceleration is thrust,
    which acts within the motors' lag: (s3, vz) are taken only ``vertical_dt_s`` ahead."""
    if dt_s <= 0.0:
        return x
    ds = dt_s / steps
    uu = np.array(u, dtype=float)
    ahead = np.array(x, dtype=float)
    for i in range(steps):
        lag = math.exp(-(i + 0.5) * ds / tau_s) if tau_s > 0 else 0.0
        uu[:2] = u[:2] + (h_now[:2] - u[:2]) * lag
        ahead = step_numpy(ahead, uu, z_star, ds, 1)
    out = np.array(x, dtype=float)
    out[HORIZONTAL] = ahead[HORIZONTAL]
    if vertical_dt_s > 0.0:
        up = step_numpy(
            np.array(x, dtype=float), np.asarray(u, dtype=float), z_star, vertical_dt_s, 1
        )
        out[[2, 6]] = up[[2, 6]]
    return out


def setpoint_for(
    u: np.ndarray,
    x: np.ndarray,
    yaw: float,
    mode: str,
    delta_s: float,
    hover_thrust: float,
) -> Setpoint:
    """The link setpoint of NMPC input u = (h (m/s^2, V), psidot (rad/s)) (SPEC.md section 4)."""
    h, psidot = np.asarray(u[:3], dtype=float), float(u[3])
    if mode == "attitude":
        a = attitude_target(h, psidot, yaw, delta_s, hover_thrust)
        return AttitudeSetpoint(a.q, a.yaw_rate, a.thrust_normalized)
    v = velocity_target(h, psidot, yaw, x[4:7], delta_s)
    return VelocitySetpoint(
        tuple(float(c) for c in v.v_ned),  # type: ignore[arg-type]
        tuple(float(c) for c in v.accel_ned),  # type: ignore[arg-type]
        v.yaw_rate,
    )
