"""The feature vector s of docs/model.md section 3: reference values and properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from vision_scenes import LAMBDA, PAPER_POINTS, camera_points, project_px

from companion.desired import DesiredConfig
from companion.vision.camera import intrinsics
from companion.vision.config import CameraModel, TargetModel
from companion.vision.geometry import rot_x, rot_y
from companion.vision.moments import (
    S4Unwrapper,
    a_star_from_target,
    moments_features,
    project_to_virtual,
    unwrap_s4,
)
from companion.vision.pipeline import features_from_points, make_feature_model

CAMERA = CameraModel(focal_length_m=LAMBDA, sensor_px=(2592, 1944), pixel_size_m=1.4e-6, binning=4)
TARGET = TargetModel(points_m=tuple(map(tuple, PAPER_POINTS)))
A_STAR = 3.2144e-6


def s_of_pose(position, roll=0.0, pitch=0.0, yaw=0.0, binning=4, points=PAPER_POINTS, model=None):
    """s from exactly projected pixels, through the companion's pixel -> s path."""
    model = model or make_feature_model(CAMERA, TARGET, DesiredConfig())
    px, _ = project_px(points, position, roll, pitch, yaw, binning)
    R_VB = rot_y(pitch) @ rot_x(roll)
    s = features_from_points(px, intrinsics(CAMERA, binning), R_VB, model)
    s[3] -= model.s4_offset_rad
    return s


def test_a_star_of_the_paper_target():
    assert a_star_from_target(PAPER_POINTS, 1.0, LAMBDA) == pytest.approx(A_STAR, rel=1e-12)
    # The paper's printed 3.572e-7 is a at 3 m (docs/model.md section 9): a scales with 1/z^2.
    assert a_star_from_target(PAPER_POINTS, 3.0, LAMBDA) == pytest.approx(3.572e-7, rel=1e-3)
    assert make_feature_model(CAMERA, TARGET, DesiredConfig()).a_star_m2 == pytest.approx(A_STAR)


@pytest.mark.parametrize("binning", [1, 4])
@pytest.mark.parametrize(
    ("position", "expected"),
    [
        ((-1.0, -0.6, -3.0), (0.881, 0.764, 3.000, 0.174)),
        ((1.0, -0.6, -3.0), (-1.0888, 0.4178, 3.000, 0.174)),
        ((0.0, 0.0, -1.0), (0.0, 0.0, 1.0, 0.0)),
    ],
)
def test_reference_values(position, expected, binning):
    yaw = 0.0 if position[2] == -1.0 else -0.174
    s = s_of_pose(position, yaw=yaw, binning=binning)
    np.testing.assert_allclose(s, expected, atol=1e-3)


@pytest.mark.parametrize("roll", [-0.3, -0.1, 0.0, 0.2, 0.3])
@pytest.mark.parametrize("pitch", [-0.3, 0.0, 0.15, 0.3])
def test_roll_and_pitch_leave_s_unchanged(roll, pitch):
    level = s_of_pose((-1.0, -0.6, -3.0), yaw=-0.174)
    tilted = s_of_pose((-1.0, -0.6, -3.0), roll=roll, pitch=pitch, yaw=-0.174)
    np.testing.assert_allclose(tilted, level, rtol=0, atol=1e-9)


def test_wrong_attitude_changes_s():
    # The invariance above is not vacuous: using the wrong roll moves s.
    model = make_feature_model(CAMERA, TARGET, DesiredConfig())
    px, _ = project_px(PAPER_POINTS, (-1.0, -0.6, -3.0), 0.2, 0.0, -0.174)
    s_wrong = features_from_points(px, intrinsics(CAMERA), np.eye(3), model)
    assert abs(s_wrong[1] - 0.764) > 0.1


def test_desired_yaw_makes_s4_zero_at_the_desired_pose():
    desired = DesiredConfig(height_m=1.35, yaw_rad=0.4)
    model = make_feature_model(CAMERA, TARGET, desired)
    s = s_of_pose((0.0, 0.0, -1.35), yaw=0.4, model=model)
    np.testing.assert_allclose(s, (0.0, 0.0, 1.0, 0.0), atol=1e-12)


poses = st.tuples(
    st.floats(-1.5, 1.5),  # x (m, NED)
    st.floats(-1.5, 1.5),  # y
    st.floats(-4.0, -0.6),  # z: above the target
    st.floats(-0.3, 0.3),  # roll
    st.floats(-0.3, 0.3),  # pitch
    st.floats(-math.pi, math.pi),  # yaw
)


def _camera_ok(position, roll, pitch, yaw):
    return bool(np.all(camera_points(PAPER_POINTS, position, roll, pitch, yaw)[:, 2] > 0.1))


@settings(max_examples=60, deadline=None)
@given(pose=poses, z_star=st.floats(0.5, 2.0))
def test_s1_s2_s3_are_the_scaled_centroid_position(pose, z_star):
    x, y, z, roll, pitch, yaw = pose
    if not _camera_ok((x, y, z), roll, pitch, yaw):
        return
    desired = DesiredConfig(height_m=z_star)
    model = make_feature_model(CAMERA, TARGET, desired)
    s = s_of_pose((x, y, z), roll, pitch, yaw, model=model)
    # Target centroid relative to the camera, in V (NED rotated by -yaw).
    rel = PAPER_POINTS.mean(axis=0) - np.array([x, y, z])
    c, sn = math.cos(yaw), math.sin(yaw)
    xv, yv = c * rel[0] + sn * rel[1], -sn * rel[0] + c * rel[1]
    np.testing.assert_allclose(s[:3], (xv / z_star, yv / z_star, -z / z_star), atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(pose=poses, perm=st.permutations(range(4)))
def test_s_does_not_depend_on_point_order(pose, perm):
    x, y, z, roll, pitch, yaw = pose
    if not _camera_ok((x, y, z), roll, pitch, yaw):
        return
    a = s_of_pose((x, y, z), roll, pitch, yaw)
    b = s_of_pose((x, y, z), roll, pitch, yaw, points=PAPER_POINTS[list(perm)])
    np.testing.assert_allclose(a, b, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(pose=poses, dyaw=st.floats(-1.2, 1.2))
def test_pure_yaw_rotates_s1_s2_and_shifts_s4(pose, dyaw):
    x, y, z, roll, pitch, yaw = pose
    if not (_camera_ok((x, y, z), roll, pitch, yaw) and _camera_ok((x, y, z), 0, 0, yaw + dyaw)):
        return
    a = s_of_pose((x, y, z), roll, pitch, yaw)
    b = s_of_pose((x, y, z), 0.0, 0.0, yaw + dyaw)
    # V turns by dyaw: the centroid turns by -dyaw in V, s3 is unchanged, s4 drops by dyaw.
    c, sn = math.cos(dyaw), math.sin(dyaw)
    np.testing.assert_allclose(b[:2], (c * a[0] + sn * a[1], -sn * a[0] + c * a[1]), atol=1e-9)
    assert b[2] == pytest.approx(a[2], abs=1e-9)
    assert unwrap_s4(b[3], a[3] - dyaw) == pytest.approx(a[3] - dyaw, abs=1e-9)


def test_s4_unwraps_across_the_pi_ambiguity():
    unwrap = S4Unwrapper()
    yaws = np.linspace(-0.5, 4.0, 200)  # turns past +-pi/2 of the principal axis twice
    s4 = np.array([unwrap(s_of_pose((0.3, -0.2, -2.0), yaw=psi)[3]) for psi in yaws])
    np.testing.assert_allclose(s4, -yaws, atol=1e-9)
    raw = np.array([s_of_pose((0.3, -0.2, -2.0), yaw=psi)[3] for psi in yaws])
    assert np.max(np.abs(np.diff(raw))) > 3.0  # the raw value does jump by pi


def test_degenerate_images_are_refused():
    with pytest.raises(ValueError, match="degenerate"):
        moments_features(np.zeros((4, 2)), LAMBDA, A_STAR)
    with pytest.raises(ValueError, match="horizon"):
        project_to_virtual(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, -0.2]]), np.eye(3), LAMBDA)
