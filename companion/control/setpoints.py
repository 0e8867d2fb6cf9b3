"""NMPC output (h, psidot) -> autopilot setpoints (docs/model.md section 5), and their inverses.

``h`` (m/s^2) is in the virtual camera frame V (yaw of the vehicle, no roll/pitch):
``h = g e3 - R_VC e3 T/m``, the acceleration of the vehicle in V. ``psi`` is the current yaw
(rad, NED), ``psidot`` the commanded yaw rate (rad/s), ``v_v`` the velocity in V (m/s),
``delta`` the sampling interval (s). Quaternions are (w, x, y, z), body FRD to NED, ZYX Euler.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.rotations import quat_from_euler

G = 9.8  # m/s^2, docs/model.md section 1


@dataclass(frozen=True)
class AttitudeTarget:
    """SET_ATTITUDE_TARGET content: ``q`` (w, x, y, z) FRD->NED, ``yaw_rate`` (rad/s, body),
    ``thrust_normalized`` in [0, 1] (hover at ``hover_thrust``), angles (rad) and the collective
    thrust per mass T/m (m/s^2) they came from."""

    q: tuple[float, float, float, float]
    yaw_rate: float
    thrust_normalized: float
    roll: float
    pitch: float
    yaw: float
    thrust_per_mass: float


@dataclass(frozen=True)
class VelocityTarget:
    """SET_POSITION_TARGET_LOCAL_NED content: velocity (m/s, NED), acceleration feed-forward
    (m/s^2, NED) and yaw rate (rad/s)."""

    v_ned: np.ndarray
    accel_ned: np.ndarray
    yaw_rate: float


def rz(psi: float) -> np.ndarray:
    """Rotation about z by ``psi`` (V -> NED for the yaw psi)."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def thrust_per_mass(h: np.ndarray) -> float:
    """T/m = |g e3 - h| (m/s^2)."""
    return math.sqrt(h[0] ** 2 + h[1] ** 2 + (h[2] - G) ** 2)


def roll_pitch(h: np.ndarray) -> tuple[float, float]:
    """(phi_d, theta_d) = (asin(h2/(T/m)), atan(h1/(h3 - g))) (rad)."""
    t = thrust_per_mass(h)
    return math.asin(h[1] / t), math.atan(h[0] / (h[2] - G))


def rotation_from_quaternion(q: tuple[float, float, float, float]) -> np.ndarray:
    """Rotation matrix (body -> NED) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def attitude_target(
    h: np.ndarray, psidot: float, psi: float, delta: float, hover_thrust: float
) -> AttitudeTarget:
    """Attitude form: ``psi_d = psi + psidot delta``; thrust ``hover_thrust (T/m)/g`` clipped
    to [0, 1] (the autopilot's range)."""
    h = np.asarray(h, dtype=float)
    t = thrust_per_mass(h)
    roll, pitch = roll_pitch(h)
    yaw = psi + psidot * delta
    return AttitudeTarget(
        q=quat_from_euler(roll, pitch, yaw),
        yaw_rate=float(psidot),
        thrust_normalized=min(1.0, max(0.0, hover_thrust * t / G)),
        roll=roll,
        pitch=pitch,
        yaw=yaw,
        thrust_per_mass=t,
    )


def velocity_target(
    h: np.ndarray,
    psidot: float,
    psi: float,
    v_v: np.ndarray,
    delta: float,
    v_max: np.ndarray | None = None,
    v_error_v: np.ndarray | None = None,
    h_ff: np.ndarray | None = None,
) -> VelocityTarget:
    """Velocity form: ``v_d^v = v^v + f_v(v^v, h, psidot) delta`` sent as ``Rz(psi) v_d^v`` with
    feed-forward ``Rz(psi) h`` (NED).

    ``v_error_v`` (m/s, V): the autopilot's own velocity error, when ``v_v`` is the true
    velocity: the target is sent in the autopilot's terms, ``v_d + v_error`` (its loop closes on
    its estimate), after the cap below, so the cap bounds the true velocity. ``h_ff`` (m/s^2,
    V): the feed-forward, when it is not ``h`` (the acceleration sent, ``h`` less a
    disturbance estimate, while the velocity moves by ``h``).

    With ``v_max`` (m/s, V, per axis) each axis of ``v_d^v`` is clipped to ``+-v_max`` and, on a
    clipped axis, a feed-forward pushing further out is dropped: the autopilot's velocity loop
    adds its own gain on ``v_d - v`` to the feed-forward, so it would otherwise fly past the
    bound the NMPC planned to.
    """
    h = np.asarray(h, dtype=float)
    v_d, clipped = _velocity_goal(h, psidot, v_v, delta, v_max)
    ff = h.copy() if h_ff is None else np.asarray(h_ff, dtype=float).copy()
    ff[clipped & (np.sign(ff) == np.sign(v_d))] = 0.0
    if v_error_v is not None:
        v_d = v_d + np.asarray(v_error_v, dtype=float)
    R = rz(psi)
    return VelocityTarget(v_ned=R @ v_d, accel_ned=R @ ff, yaw_rate=float(psidot))


def _velocity_goal(
    h: np.ndarray, psidot: float, v_v: np.ndarray, delta: float, v_max: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """``v^v + f_v delta`` (m/s, V) clipped per axis to ``+-v_max``, and which axes were."""
    v = np.asarray(v_v, dtype=float)
    f_v = np.array([psidot * v[1] + h[0], -psidot * v[0] + h[1], h[2]])
    v_d = v + f_v * delta
    if v_max is None:
        return v_d, np.zeros(3, dtype=bool)
    lim = np.asarray(v_max, dtype=float)
    return np.clip(v_d, -lim, lim), np.abs(v_d) > lim


def velocity_move(
    h: np.ndarray, psidot: float, v_v: np.ndarray, delta: float, v_max: np.ndarray | None = None
) -> np.ndarray:
    """(3,) m/s^2, V: the acceleration a velocity target of :func:`velocity_target` asks of the
    autopilot's velocity loop, ``(v_d - v^v) / delta`` with the bound's clip."""
    v_d, _ = _velocity_goal(np.asarray(h, dtype=float), psidot, v_v, delta, v_max)
    return (v_d - np.asarray(v_v, dtype=float)) / delta


# ------------------------------------------------------------------ inverses (for tests, logs)
def h_from_attitude(q: tuple[float, float, float, float], thrust_per_mass_: float) -> np.ndarray:
    """h (V of the attitude's own yaw) produced by attitude ``q`` and thrust per mass:
    ``g e3 - Rz(yaw)^T R_NC e3 T/m``."""
    R = rotation_from_quaternion(q)
    yaw = math.atan2(R[1, 0], R[0, 0])
    body_z_v = rz(yaw).T @ R[:, 2]
    return np.array([0.0, 0.0, G]) - body_z_v * thrust_per_mass_


def thrust_per_mass_from_normalized(thrust_normalized: float, hover_thrust: float) -> float:
    """T/m (m/s^2) of a normalized thrust, the inverse of the attitude form's scaling."""
    return thrust_normalized * G / hover_thrust


def h_from_velocity_target(target: VelocityTarget, psi: float) -> np.ndarray:
    """h (V) from the acceleration feed-forward of a velocity target at yaw ``psi``."""
    return rz(psi).T @ np.asarray(target.accel_ned, dtype=float)
