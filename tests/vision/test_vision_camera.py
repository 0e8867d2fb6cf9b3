"""Camera model: intrinsics per binning, undistortion, camera mounting rotation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from vision_scenes import PAPER_POINTS, camera_points, r_nc

from companion.desired import DesiredConfig
from companion.vision.camera import binning_of, intrinsics, pixels_to_metric, rebin
from companion.vision.config import CameraModel, TargetModel
from companion.vision.geometry import euler_to_matrix, rot_x, rot_y
from companion.vision.pipeline import features_from_points, make_feature_model

BASE = dict(focal_length_m=2.8e-3, sensor_px=(2592, 1944), pixel_size_m=1.4e-6, binning=4)


def test_intrinsics_follow_the_binning():
    cam = CameraModel(**BASE)
    full, binned = intrinsics(cam, 1), intrinsics(cam)
    assert (full.focal_px, full.cx, full.cy, full.size) == (2000.0, 1295.5, 971.5, (2592, 1944))
    assert (binned.focal_px, binned.cx, binned.cy, binned.size) == (500.0, 323.5, 242.5, (648, 486))
    # A point seen at the same place in both images has the same metric coordinates.
    p_full = np.array([[1500.25, 700.75]])
    p_binned = np.array([[rebin(1500.25, 1, 4), rebin(700.75, 1, 4)]])
    np.testing.assert_allclose(pixels_to_metric(p_full, full), pixels_to_metric(p_binned, binned))


def test_metric_plane_convention():
    cam = CameraModel(**BASE)
    intr = intrinsics(cam)
    # col = cx + u / pixel with pixel = 1.4 um * 4.
    u, n = pixels_to_metric(np.array([[323.5 + 10.0, 242.5 - 4.0]]), intr)[0]
    assert u == pytest.approx(10.0 * 5.6e-6)
    assert n == pytest.approx(-4.0 * 5.6e-6)


def test_focal_length_in_pixels_and_principal_point_at_profile_binning():
    cam = CameraModel(
        focal_length_m=2.8e-3,
        sensor_px=(2592, 1944),
        focal_length_px=500.0,
        binning=4,
        principal_point_px=(320.0, 240.0),
    )
    full = intrinsics(cam, 1)
    assert full.focal_px == 2000.0
    assert (full.cx, full.cy) == (320.0 * 4 + 1.5, 240.0 * 4 + 1.5)
    assert intrinsics(cam, 4).cx == 320.0


def test_undistortion_inverts_opencv_projection():
    dist = (-0.28, 0.09, 0.0012, -0.0008, -0.01)
    cam = CameraModel(**BASE, distortion=dist)
    intr = intrinsics(cam)
    xy = np.array([[0.0, 0.0], [0.4, 0.3], [-0.55, 0.35], [0.6, -0.42]])
    obj = np.column_stack((xy, np.ones(len(xy))))
    px, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), intr.matrix, np.array(dist))
    px = px.reshape(-1, 2)
    assert np.max(np.abs(px[1:, 0] - (intr.cx + 500 * xy[1:, 0]))) > 5  # distortion matters
    np.testing.assert_allclose(pixels_to_metric(px, intr) / 2.8e-3, xy, atol=1e-9)


def test_camera_mounting_rotation_is_undone():
    # A camera pitched 0.2 rad and rolled 0.05 rad on the body sees the target elsewhere,
    # but the features are those of the ideal camera.
    mount = (0.05, 0.2, 0.0)
    R_BC = euler_to_matrix(*mount)
    target = TargetModel(points_m=tuple(map(tuple, PAPER_POINTS)))
    ideal = CameraModel(**BASE)
    mounted = CameraModel(**BASE, camera_to_body_rpy_rad=mount)
    position, roll, pitch, yaw = (-1.0, -0.6, -3.0), 0.1, -0.05, -0.174
    pb = camera_points(PAPER_POINTS, position, roll, pitch, yaw)  # body frame
    pc = pb @ R_BC  # camera frame: R_BC^T pb
    px = np.column_stack((323.5 + 500 * pc[:, 0] / pc[:, 2], 242.5 + 500 * pc[:, 1] / pc[:, 2]))
    R_VB = rot_y(pitch) @ rot_x(roll)
    s_mounted = features_from_points(
        px, intrinsics(mounted), R_VB, make_feature_model(mounted, target, DesiredConfig())
    )
    np.testing.assert_allclose(s_mounted, (0.881, 0.764, 3.0, 0.174), atol=1e-3)
    s_ignored = features_from_points(
        px, intrinsics(ideal), R_VB, make_feature_model(ideal, target, DesiredConfig())
    )
    assert abs(s_ignored[0] - 0.881) > 0.3


def test_binning_of_image_sizes():
    assert binning_of((486, 648), (2592, 1944)) == 4
    assert binning_of((1944, 2592, 3), (2592, 1944)) == 1
    with pytest.raises(ValueError, match="640x480"):
        binning_of((480, 640), (2592, 1944))


def test_reference_matrix_matches_spec_convention():
    # The test helper's R_NC and the companion's agree (both from docs/model.md section 1).
    np.testing.assert_allclose(r_nc(0.1, -0.2, 0.3), euler_to_matrix(0.1, -0.2, 0.3), atol=1e-15)
