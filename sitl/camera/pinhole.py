"""Pinhole projection of NED points into the SITL camera (docs/model.md section 1).

The camera frame is the body frame, FRD, looking down along body z. A point ``p`` (NED, m)
is ``zeta_c = R_NC^T (p - p_vehicle)`` in the camera, its metric image coordinates are
``u = lambda x/z``, ``n = lambda y/z`` and its pixel is ``(col, row) = (cx + u/pixel,
cy + n/pixel)`` with ``pixel = pixel_size_m * binning``. Pixel centres sit at integer
coordinates, so the image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sitl.config import CameraConfig

# Depths below this (m) count as "behind the camera": the projection would blow up.
MIN_DEPTH_M = 1e-6


def image_size(cam: CameraConfig) -> tuple[int, int]:
    """Streamed image size (width, height) in binned pixels."""
    return cam.sensor_px[0] // cam.binning, cam.sensor_px[1] // cam.binning


def intrinsics(cam: CameraConfig) -> tuple[float, float, float, int, int]:
    """Return ``(fx_px, cx, cy, width, height)`` in binned pixels.

    ``fx_px = focal_length_m / (pixel_size_m * binning)`` (square pixels, so fy = fx); the
    principal point defaults to the image centre ``((W-1)/2, (H-1)/2)``.
    """
    width, height = image_size(cam)
    fx = cam.focal_length_m / (cam.pixel_size_m * cam.binning)
    if cam.principal_point_px is None:
        cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    else:
        cx, cy = float(cam.principal_point_px[0]), float(cam.principal_point_px[1])
    return fx, cx, cy, width, height


def rotation_body_to_ned(q_body_to_ned: Sequence[float]) -> np.ndarray:
    """Rotation matrix R_NC (3x3) of the unit quaternion ``(w, x, y, z)``, body FRD -> NED.

    The quaternion is normalised first, so a slightly denormalised state is harmless.
    """
    w, x, y, z = np.asarray(q_body_to_ned, dtype=float) / np.linalg.norm(q_body_to_ned)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` of ZYX Euler angles (rad).

    ``R_NC = Rz(yaw) Ry(pitch) Rx(roll)`` (docs/model.md section 1).
    """
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def points_in_camera(
    points_ned: np.ndarray, position_ned: Sequence[float], q_body_to_ned: Sequence[float]
) -> np.ndarray:
    """Points (N,3) NED (m) expressed in the camera frame C = body FRD (m): R_NC^T (p - p_v)."""
    R = rotation_body_to_ned(q_body_to_ned)
    rel = np.asarray(points_ned, dtype=float).reshape(-1, 3) - np.asarray(position_ned, float)
    return rel @ R  # row-wise R^T rel


def project_points(
    points_ned: np.ndarray,
    position_ned: Sequence[float],
    q_body_to_ned: Sequence[float],
    cam: CameraConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Project points (N,3) NED (m) into the image.

    Returns ``(pixels, depth)``: pixels (N,2) as (col, row) in binned pixels and the depth
    (N,) in m along the camera's optical axis (camera z). A point with depth <= 1e-6 m is
    behind the camera and gets NaN pixels.
    """
    fx, cx, cy, _, _ = intrinsics(cam)
    zc = points_in_camera(points_ned, position_ned, q_body_to_ned)
    depth = zc[:, 2]
    pixels = np.full((zc.shape[0], 2), np.nan)
    front = depth > MIN_DEPTH_M
    pixels[front, 0] = cx + fx * zc[front, 0] / depth[front]
    pixels[front, 1] = cy + fx * zc[front, 1] / depth[front]
    return pixels, depth


def inside_image(pixels: np.ndarray, depth: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Per point (N,) bool: in front of the camera and its centre inside the image area.

    The image area is ``[-0.5, W - 0.5) x [-0.5, H - 0.5)`` (pixel centres at integers).
    """
    _, _, _, width, height = intrinsics(cam)
    with np.errstate(invalid="ignore"):
        return (
            (depth > MIN_DEPTH_M)
            & (pixels[:, 0] >= -0.5)
            & (pixels[:, 0] < width - 0.5)
            & (pixels[:, 1] >= -0.5)
            & (pixels[:, 1] < height - 0.5)
        )


def min_edge_px(pixels: np.ndarray, depth: np.ndarray, cam: CameraConfig) -> float:
    """Smallest distance (binned px) of a projected point to the image border: negative when a
    point is outside the image, -1e9 when one is behind the camera (the truth log's
    ``min_edge_px``; ``pixels``, ``depth`` as :func:`project_points` returns them)."""
    _, _, _, width, height = intrinsics(cam)
    with np.errstate(invalid="ignore"):
        edge = np.minimum.reduce(
            [
                pixels[:, 0] + 0.5,
                width - 0.5 - pixels[:, 0],
                pixels[:, 1] + 0.5,
                height - 0.5 - pixels[:, 1],
            ]
        )
    edge = np.where(depth > MIN_DEPTH_M, edge, -np.inf)
    value = float(edge.min())
    return value if math.isfinite(value) else -1e9
