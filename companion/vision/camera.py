"""Pixels to the metric image plane and rays (pure functions, docs/model.md sections 1 and 3).

Pixel (col, row) relates to the metric image plane (u, n) (m, u along camera x, n along
camera y) by ``col = cx + u / pixel``, ``row = cy + n / pixel`` with ``pixel`` the binned
pixel size, pixel centres at integer coordinates. Binning by ``b`` maps an unbinned
coordinate ``c`` to ``(c + 0.5) / b - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from companion.vision.config import CameraModel
from companion.vision.geometry import euler_to_matrix


@dataclass(frozen=True)
class Intrinsics:
    """Camera intrinsics of frames binned by ``binning``.

    ``focal_px`` is lambda over the binned pixel size, ``cx``/``cy`` the principal point
    (px), ``size`` the image (width, height), ``lambda_m`` the focal length (m).
    """

    focal_px: float
    cx: float
    cy: float
    size: tuple[int, int]
    binning: int
    lambda_m: float
    distortion: np.ndarray | None

    @property
    def matrix(self) -> np.ndarray:
        """OpenCV camera matrix K (3x3)."""
        return np.array(
            [[self.focal_px, 0.0, self.cx], [0.0, self.focal_px, self.cy], [0.0, 0.0, 1.0]]
        )


def rebin(coord_px: float, from_binning: int, to_binning: int) -> float:
    """A pixel coordinate of an image binned by ``from_binning`` in one binned by ``to_binning``."""
    return (coord_px + 0.5) * from_binning / to_binning - 0.5


def binning_of(shape: tuple[int, ...], sensor_px: tuple[int, int]) -> int:
    """Binning factor of an image of ``shape`` (rows, cols[, ch]) from a ``sensor_px`` sensor.

    Raises ValueError if the image is not the sensor size divided by one integer.
    """
    rows, cols = int(shape[0]), int(shape[1])
    width, height = sensor_px
    if cols <= 0 or width % cols or height % rows or width // cols != height // rows:
        raise ValueError(
            f"image of {cols}x{rows} px is not the {width}x{height} sensor divided by an integer"
        )
    return width // cols


def intrinsics(camera: CameraModel, binning: int | None = None) -> Intrinsics:
    """Intrinsics of ``camera`` for frames binned by ``binning`` (default: the profile's)."""
    b = camera.binning if binning is None else binning
    width, height = camera.sensor_px
    if b < 1 or width % b or height % b:
        raise ValueError(f"binning {b} does not divide the {width}x{height} sensor")
    size = (width // b, height // b)
    if camera.principal_point_px is None:
        cx, cy = (size[0] - 1) / 2.0, (size[1] - 1) / 2.0
    else:
        cx = rebin(camera.principal_point_px[0], camera.binning, b)
        cy = rebin(camera.principal_point_px[1], camera.binning, b)
    dist = None if camera.distortion is None else np.asarray(camera.distortion, dtype=float)
    return Intrinsics(
        focal_px=camera.focal_length_px_full / b,
        cx=cx,
        cy=cy,
        size=size,
        binning=b,
        lambda_m=camera.focal_length_m,
        distortion=dist,
    )


def pixels_to_normalized(points_px: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N, 2) pixels (col, row) -> (N, 2) normalized image plane (u/lambda, n/lambda).

    Removes lens distortion of the points (not of the image) when the model has one.
    """
    pts = np.asarray(points_px, dtype=float).reshape(-1, 2)
    if intr.distortion is None or not np.any(intr.distortion):
        return np.column_stack(((pts[:, 0] - intr.cx), (pts[:, 1] - intr.cy))) / intr.focal_px
    # Iterative inverse of OpenCV's model; the default 5 iterations leave ~1e-3 px at the
    # corners of a wide lens, 20 bring it under 1e-6 px.
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)
    out = cv2.undistortPoints(
        pts.reshape(-1, 1, 2), intr.matrix, intr.distortion, None, None, None, criteria
    )
    return out.reshape(-1, 2)


def pixels_to_metric(points_px: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N, 2) pixels -> (N, 2) metric image plane (u, n) in m, camera frame C."""
    return pixels_to_normalized(points_px, intr) * intr.lambda_m


def normalized_to_rays(points_norm: np.ndarray) -> np.ndarray:
    """(N, 2) normalized image points -> (N, 3) rays (x/z, y/z, 1) in the camera frame."""
    pts = np.asarray(points_norm, dtype=float).reshape(-1, 2)
    return np.column_stack((pts, np.ones(len(pts))))


def camera_to_body(camera: CameraModel) -> np.ndarray:
    """Fixed mounting rotation R_BC (camera frame -> FRD body) of the profile."""
    return euler_to_matrix(*camera.camera_to_body_rpy_rad)
