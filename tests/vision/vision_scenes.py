"""Test scenes for the vision tests: an independent pinhole projection and rendered frames.

The projection here is written from docs/model.md section 1 directly, not with the companion's
functions, so that a convention error in the companion cannot cancel out in the tests.
"""

from __future__ import annotations

import numpy as np

from companion.vision.synthetic import render_target

PAPER_POINTS = np.array(
    [[0.25, 0.2, 0.0], [-0.25, 0.2, 0.0], [-0.25, -0.2, 0.0], [0.25, -0.2, 0.0]]
)
SENSOR = (2592, 1944)
FOCAL_FULL_PX = 2000.0  # 2.8 mm / 1.4 um
LAMBDA = 2.8e-3
DISC_RADIUS = 0.03


def r_nc(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_NC = Rz(yaw) Ry(pitch) Rx(roll), written out element by element."""
    cf, sf = np.cos(roll), np.sin(roll)
    ct, st = np.cos(pitch), np.sin(pitch)
    cp, sp = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
            [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
            [-st, sf * ct, cf * ct],
        ]
    )


def camera_points(points, position, roll, pitch, yaw) -> np.ndarray:
    """zeta^c = R_NC^T (p - zeta^n), (N, 3) m."""
    return (np.asarray(points, float) - np.asarray(position, float)) @ r_nc(roll, pitch, yaw)


def project_px(points, position, roll, pitch, yaw, binning=4, R_BC=None):
    """(N, 2) pixels (col, row) and (N,) depths (m) of NED points; principal point at the
    image centre of frames binned by ``binning``. ``R_BC`` is an optional camera mounting
    (camera -> body) rotation."""
    pc = camera_points(points, position, roll, pitch, yaw)
    if R_BC is not None:
        pc = pc @ np.asarray(R_BC)  # body -> camera: R_BC^T applied to row vectors
    f = FOCAL_FULL_PX / binning
    cx, cy = (SENSOR[0] / binning - 1) / 2, (SENSOR[1] / binning - 1) / 2
    return np.column_stack((cx + f * pc[:, 0] / pc[:, 2], cy + f * pc[:, 1] / pc[:, 2])), pc[:, 2]


def render_pose(
    position,
    roll=0.0,
    pitch=0.0,
    yaw=0.0,
    binning=4,
    seed=0,
    noise_std=2.0,
    blur_sigma_px=0.7,
    clutter=0,
    points=PAPER_POINTS,
):
    """A rendered greyscale frame of the target and the exact pixel centres of its discs."""
    centres, depth = project_px(points, position, roll, pitch, yaw, binning)
    radii = FOCAL_FULL_PX / binning * DISC_RADIUS / depth
    size = (SENSOR[0] // binning, SENSOR[1] // binning)
    rng = np.random.default_rng(seed)
    image = render_target(size, centres, radii, rng, noise_std, blur_sigma_px, clutter)
    return image, centres


def match(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 2) errors of ``found`` against the nearest true centre (found - truth)."""
    d = np.linalg.norm(found[:, None, :] - truth[None, :, :], axis=2)
    return found - truth[d.argmin(axis=1)]
