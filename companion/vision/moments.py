"""Virtual-camera image moments: the feature vector s of docs/model.md section 3 (pure functions).

Rays in the camera frame C are rotated into the virtual camera V (same origin and yaw as the
camera, zero roll and pitch) and projected back onto V's metric image plane; the moments of
those points give ``s = (s1, s2, s3, s4)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from companion.vision.geometry import rot_z


def project_to_virtual(rays_c: np.ndarray, R_VC: np.ndarray, lambda_m: float) -> np.ndarray:
    """(N, 3) rays in C -> (N, 2) points (u^v, n^v) in m on the virtual image plane.

    ``R_VC`` (3x3) rotates camera-frame vectors into V, e.g. ``Ry(theta) Rx(phi) R_BC``.
    Raises ValueError for a ray that does not point below the virtual camera (r_z <= 0).
    """
    rays_v = np.asarray(rays_c, dtype=float).reshape(-1, 3) @ np.asarray(R_VC, dtype=float).T
    if np.any(rays_v[:, 2] <= 1e-9):
        raise ValueError("a ray points at or above the horizon of the virtual camera")
    return lambda_m * rays_v[:, :2] / rays_v[:, 2:3]


def image_moments(points_m: np.ndarray) -> tuple[float, float, float, float, float]:
    """Centroid and second central moments of (N, 2) image points (m).

    Returns ``(u_g, n_g, mu20, mu02, mu11)``: the centroid, and central moments that are sums
    over the points, not averages (docs/model.md section 3).
    """
    pts = np.asarray(points_m, dtype=float).reshape(-1, 2)
    centroid = pts.mean(axis=0)
    d = pts - centroid
    return (
        float(centroid[0]),
        float(centroid[1]),
        float(d[:, 0] @ d[:, 0]),
        float(d[:, 1] @ d[:, 1]),
        float(d[:, 0] @ d[:, 1]),
    )


def moments_features(points_virtual_m: np.ndarray, lambda_m: float, a_star_m2: float) -> np.ndarray:
    """``s = (s1, s2, s3, s4)`` from (N, 2) points on the virtual image plane (m).

    ``s3 = sqrt(a*/a)``, ``s1 = s3 u_g / lambda``, ``s2 = s3 n_g / lambda``,
    ``s4 = 0.5 atan2(2 mu11, mu20 - mu02)`` in (-pi/2, pi/2] (not unwrapped, no offset).
    Raises ValueError if the points are (nearly) coincident (a = 0).
    """
    u_g, n_g, mu20, mu02, mu11 = image_moments(points_virtual_m)
    a = mu20 + mu02
    if not a > 1e-12 * lambda_m * lambda_m:
        raise ValueError(f"degenerate target image: a = {a:.3g} m^2")
    s3 = math.sqrt(a_star_m2 / a)
    return np.array(
        [s3 * u_g / lambda_m, s3 * n_g / lambda_m, s3, 0.5 * math.atan2(2.0 * mu11, mu20 - mu02)]
    )


def project_target(
    points_ned_m: Sequence[Sequence[float]],
    camera_ned_m: Sequence[float],
    yaw_rad: float,
    lambda_m: float,
) -> np.ndarray:
    """(N, 2) virtual image points (m) of NED target points seen from a camera at
    ``camera_ned_m`` with yaw ``yaw_rad`` (the virtual camera needs no roll or pitch)."""
    rel = np.asarray(points_ned_m, dtype=float) - np.asarray(camera_ned_m, dtype=float)
    rel_v = rel @ rot_z(yaw_rad)  # row-wise Rz(psi)^T rel: NED -> V
    if np.any(rel_v[:, 2] <= 0):
        raise ValueError("a target point is not below the camera")
    return lambda_m * rel_v[:, :2] / rel_v[:, 2:3]


def desired_camera_position(points_ned_m: Sequence[Sequence[float]], height_m: float) -> np.ndarray:
    """NED position (m) of the desired pose: ``height_m`` above the target's centroid."""
    centroid = np.asarray(points_ned_m, dtype=float).mean(axis=0)
    return centroid - np.array([0.0, 0.0, height_m])


def a_star_from_target(
    points_ned_m: Sequence[Sequence[float]], height_m: float, lambda_m: float
) -> float:
    """a* (m^2): ``a = mu20 + mu02`` of the target seen from ``height_m`` above its centroid.

    Independent of yaw for a horizontal target. The paper's target at 1 m, lambda 2.8 mm:
    3.2144e-6 m^2.
    """
    cam = desired_camera_position(points_ned_m, height_m)
    _, _, mu20, mu02, _ = image_moments(project_target(points_ned_m, cam, 0.0, lambda_m))
    return mu20 + mu02


def s4_at_desired(
    points_ned_m: Sequence[Sequence[float]], height_m: float, yaw_rad: float, lambda_m: float
) -> float:
    """Raw s4 (rad) at the desired pose; the features subtract it so that s4* = 0.

    Zero for the paper's target (axes along N/E) and desired yaw 0.
    """
    cam = desired_camera_position(points_ned_m, height_m)
    _, _, mu20, mu02, mu11 = image_moments(project_target(points_ned_m, cam, yaw_rad, lambda_m))
    return 0.5 * math.atan2(2.0 * mu11, mu20 - mu02)


def wrap_s4(delta_rad: float, period_rad: float = math.pi) -> float:
    """``delta_rad`` wrapped into [-period/2, period/2)."""
    return (delta_rad + period_rad / 2.0) % period_rad - period_rad / 2.0


def unwrap_s4(raw_rad: float, previous_rad: float | None, period_rad: float = math.pi) -> float:
    """The value of ``raw_rad`` modulo ``period_rad`` closest to ``previous_rad`` (rad).

    ``0.5 atan2(...)`` is defined modulo pi: it jumps by pi where the principal axis crosses
    +-pi/2. With no previous value, ``raw_rad`` is wrapped into [-period/2, period/2).
    """
    if previous_rad is None:
        return wrap_s4(raw_rad, period_rad)
    return previous_rad + wrap_s4(raw_rad - previous_rad, period_rad)


class S4Unwrapper:
    """Continuous s4 across frames: holds the last unwrapped value (rad).

    ``offset_rad`` (s4 at the desired pose) is subtracted from every raw value first.
    Call :meth:`reset` when the target has been out of sight long enough that the yaw may
    have turned by more than a quarter period.
    """

    def __init__(self, offset_rad: float = 0.0, period_rad: float = math.pi) -> None:
        self.offset_rad = offset_rad
        self.period_rad = period_rad
        self.previous_rad: float | None = None

    def __call__(self, raw_rad: float) -> float:
        self.previous_rad = unwrap_s4(raw_rad - self.offset_rad, self.previous_rad, self.period_rad)
        return self.previous_rad

    def reset(self) -> None:
        self.previous_rad = None
