"""Frame + attitude history -> s, end to end on rendered frames."""

from __future__ import annotations

import numpy as np
import pytest
from vision_scenes import PAPER_POINTS, render_pose

from companion.desired import DesiredConfig
from companion.vision.attitude import AttitudeHistory
from companion.vision.config import CameraModel, TargetModel, VisionConfig
from companion.vision.frame import Frame
from companion.vision.geometry import euler_to_quat
from companion.vision.pipeline import VisionPipeline, features_from_frame
from companion.vision.reasons import RejectReason

CAMERA = CameraModel(focal_length_m=2.8e-3, sensor_px=(2592, 1944), pixel_size_m=1.4e-6, binning=4)
TARGET = TargetModel(points_m=tuple(map(tuple, PAPER_POINTS)))
PAPER_S = np.array([0.881, 0.764, 3.0, 0.174])


def pipeline() -> VisionPipeline:
    return VisionPipeline(CAMERA, TARGET, VisionConfig(), DesiredConfig())


def test_paper_pose_with_tilt_gives_the_paper_s():
    p = pipeline()
    roll, pitch, yaw = -0.12, 0.08, -0.174
    image, _ = render_pose((-1.0, -0.6, -3.0), roll, pitch, yaw, seed=1, clutter=8)
    p.history.append(900_000, euler_to_quat(roll, pitch, yaw))
    p.history.append(1_100_000, euler_to_quat(roll, pitch, yaw))
    r = p.process(Frame(image, 7, 1_000_000, 4))
    assert r.ok, r.detail
    assert (r.frame_number, r.capture_time_us) == (7, 1_000_000)
    np.testing.assert_allclose(r.s, PAPER_S, atol=2e-3)
    assert r.roll_pitch_rad == pytest.approx((roll, pitch), abs=1e-9)


def test_capture_time_selects_the_interpolated_attitude():
    # Attitude samples at 0 and 20 ms with roll 0 and 0.2; the frame was exposed at 10 ms with
    # roll 0.1. Only the interpolated attitude gives the right s.
    image, _ = render_pose((-1.0, -0.6, -3.0), 0.1, 0.0, -0.174, seed=2)
    errors = {}
    for t_us in (0, 10_000, 20_000):
        p = pipeline()
        p.history.append(0, euler_to_quat(0.0, 0.0, -0.174))
        p.history.append(20_000, euler_to_quat(0.2, 0.0, -0.174))
        r = p.process(Frame(image, 1, t_us, 4))
        errors[t_us] = float(np.max(np.abs(r.s - PAPER_S)))
    assert errors[10_000] < 2e-3
    assert errors[0] > 0.1 and errors[20_000] > 0.1


def test_rejections_carry_their_reason():
    p = pipeline()
    image, _ = render_pose((-1.0, -0.6, -3.0), 0.0, 0.0, -0.174, seed=3)
    r = p.process(Frame(image, 1, 5_000, 4))
    assert r.reason is RejectReason.ATTITUDE_UNAVAILABLE and r.s is None
    p.history.append(1_000_000, euler_to_quat(0.0, 0.0, -0.174))
    r = p.process(Frame(image, 2, 5_000, 4))
    assert r.reason is RejectReason.ATTITUDE_TOO_OLD
    assert "older than the attitude history" in r.detail
    assert r.points_px is not None  # the detection itself was fine
    r = p.process(Frame(image, 3, 2_000_000, 4))
    assert r.reason is RejectReason.ATTITUDE_TOO_NEW
    blank = np.full_like(image, 70)
    r = p.process(Frame(blank, 4, 1_000_000, 4))
    assert r.reason is RejectReason.NO_CONTRAST


def test_s4_is_continuous_over_a_yaw_sweep():
    p = pipeline()
    s4 = []
    for k, yaw in enumerate(np.linspace(1.2, 2.0, 5)):  # raw s4 wraps at yaw = pi/2
        image, _ = render_pose((0.0, 0.0, -2.0), 0.0, 0.0, yaw, seed=k)
        p.history.append(k * 100_000, euler_to_quat(0.0, 0.0, yaw))
        r = p.process(Frame(image, k, k * 100_000, 4))
        assert r.ok, r.detail
        s4.append(r.s[3])
    np.testing.assert_allclose(s4, -np.linspace(1.2, 2.0, 5), atol=2e-3)


def test_pure_function_gives_the_same_answer():
    image, _ = render_pose((0.2, -0.3, -2.2), 0.05, 0.1, 0.3, seed=4)
    history = AttitudeHistory()
    history.append(0, euler_to_quat(0.05, 0.1, 0.3))
    p = pipeline()
    a = features_from_frame(Frame(image, 0, 0, 4), history, p.detector, p.model)
    p.history.append(0, euler_to_quat(0.05, 0.1, 0.3))
    p.detector.reset()  # search the whole frame again, as the first call did
    b = p.process(Frame(image, 0, 0, 4))
    np.testing.assert_allclose(a.s, b.s, atol=1e-12)
    # s3 = z / z*: 2.2 m above a 1 m desired height.
    assert a.s[2] == pytest.approx(2.2, abs=2e-3)
