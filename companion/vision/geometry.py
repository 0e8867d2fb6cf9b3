"""Rotations and quaternions of docs/model.md section 1 (pure numpy, no state).

Conventions: ZYX Euler angles (roll phi, pitch theta, yaw psi, rad) with
``R_NB = Rz(psi) Ry(theta) Rx(phi)`` mapping FRD body vectors into NED; quaternions are
``(w, x, y, z)`` of the same rotation (body FRD -> NED), Hamilton convention.
"""

from __future__ import annotations

import math

import numpy as np


def rot_x(angle_rad: float) -> np.ndarray:
    """Rotation about x by ``angle_rad`` (3x3, active)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation about y by ``angle_rad`` (3x3, active)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation about z by ``angle_rad`` (3x3, active)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` (ZYX Euler, e.g. body FRD -> NED)."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def matrix_to_euler(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`euler_to_matrix`: (roll, pitch, yaw) in rad, pitch in [-pi/2, pi/2]."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


def quat_to_matrix(q: np.ndarray | tuple[float, float, float, float]) -> np.ndarray:
    """Rotation matrix of the unit quaternion ``q = (w, x, y, z)`` (normalized here)."""
    w, x, y, z = np.asarray(q, dtype=float) / float(np.linalg.norm(q))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` of ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def slerp(q0: np.ndarray, q1: np.ndarray, fraction: float) -> np.ndarray:
    """Spherical linear interpolation from unit quaternion ``q0`` (fraction 0) to ``q1`` (1).

    Takes the short way round (q and -q are the same rotation); returns a unit quaternion.
    """
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        # Nearly parallel: sin(angle) ~ 0, the normalized lerp is exact to rounding here.
        q = q0 + fraction * (q1 - q0)
        return q / np.linalg.norm(q)
    angle = math.acos(dot)
    sin_angle = math.sin(angle)
    w0 = math.sin((1.0 - fraction) * angle) / sin_angle
    w1 = math.sin(fraction * angle) / sin_angle
    return w0 * q0 + w1 * q1


def virtual_from_body(R_NB: np.ndarray) -> np.ndarray:
    """``R_VB = Rz(psi)^T R_NB = Ry(theta) Rx(phi)``: body FRD -> virtual camera V.

    Computed from the matrix, not via Euler angles, so it stays exact near any attitude.
    """
    yaw = math.atan2(float(R_NB[1, 0]), float(R_NB[0, 0]))
    return rot_z(-yaw) @ R_NB
