"""Point detection on rendered frames: sub-pixel accuracy, rejections, region of interest."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from vision_scenes import match, render_pose

from companion.vision.config import CameraModel, DetectorConfig, RoiConfig
from companion.vision.detector import PointDetector
from companion.vision.reasons import RejectReason
from companion.vision.synthetic import draw_discs, finish, textured_ground

CAMERA = CameraModel(focal_length_m=2.8e-3, sensor_px=(2592, 1944), pixel_size_m=1.4e-6, binning=4)
POSES = [
    ((-1.0, -0.6, -3.0), 0.0, 0.0, -0.174),
    ((0.0, 0.0, -1.0), 0.0, 0.0, 0.0),
    ((0.3, -0.2, -1.6), -0.1, -0.08, 0.6),
    ((-0.4, 0.5, -2.4), -0.2, 0.15, -1.1),
    ((0.1, 0.1, -3.8), 0.05, 0.05, 2.0),
    ((0.2, 0.2, -1.2), -0.1, -0.15, 0.3),
]


def detector(roi=False, **kw):
    return PointDetector(DetectorConfig(**kw), CAMERA, 4, RoiConfig(enabled=roi))


def test_centres_better_than_a_tenth_of_a_pixel_rms():
    errors = []
    for seed, (pos, roll, pitch, yaw) in enumerate(POSES):
        image, truth = render_pose(pos, roll, pitch, yaw, seed=seed, clutter=15, blur_sigma_px=0.8)
        det = detector().detect(image)
        assert det.ok, det.detail
        errors.append(match(det.points_px, truth))
    e = np.concatenate(errors)
    rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    assert rms < 0.1, rms
    assert np.max(np.abs(e)) < 0.3


def test_full_resolution_frame():
    image, truth = render_pose((-1.0, -0.6, -3.0), 0.1, 0.0, -0.174, binning=1, clutter=10)
    det = detector().detect(image)
    assert det.ok, det.detail
    assert np.sqrt(np.mean(np.sum(match(det.points_px, truth) ** 2, axis=1))) < 0.2


def _scene(centres, radii, seed=3, level=230.0):
    rng = np.random.default_rng(seed)
    image = textured_ground((648, 486), rng)
    draw_discs(image, np.asarray(centres, float), np.asarray(radii, float), level)
    return finish(image, rng, 2.0, 0.7)


SQUARE = [[200.0, 150.0], [300.0, 150.0], [300.0, 230.0], [200.0, 230.0]]


def test_missing_blob_is_rejected():
    det = detector().detect(_scene(SQUARE[:3], [6.0] * 3))
    assert det.reason is RejectReason.TOO_FEW_BLOBS
    assert "found 3 blobs, expected 4" in det.detail
    assert det.points_px is None


def test_extra_blob_is_rejected():
    det = detector().detect(_scene([*SQUARE, [450.0, 400.0]], [6.0] * 5))
    assert det.reason is RejectReason.TOO_MANY_BLOBS
    assert "found 5 blobs" in det.detail


def test_blob_on_the_border_is_rejected():
    det = detector().detect(_scene([*SQUARE[:3], [2.0, 300.0]], [6.0] * 4))
    assert det.reason is RejectReason.TOUCHING_BORDER


def test_area_outlier_is_rejected():
    det = detector().detect(_scene(SQUARE, [6.0, 6.0, 6.0, 14.0]))
    assert det.reason is RejectReason.AREA_OUTLIER
    # ... and accepted when the profile allows that spread.
    assert detector(max_area_ratio=8.0).detect(_scene(SQUARE, [6.0, 6.0, 6.0, 14.0])).ok


def test_hidden_target_is_no_contrast():
    rng = np.random.default_rng(0)
    det = detector().detect(finish(textured_ground((648, 486), rng), rng))
    assert det.reason is RejectReason.NO_CONTRAST


def test_bright_clutter_outside_the_blob_filter_is_ignored():
    rng = np.random.default_rng(4)
    image = textured_ground((648, 486), rng)
    cv2.rectangle(image, (420, 300), (520, 400), 230.0, -1)  # too large
    cv2.line(image, (40, 420), (300, 470), 230.0, 3)  # too thin for its bounding box
    cv2.circle(image, (600, 60), 1, 230.0, -1)  # too small
    draw_discs(image, np.array(SQUARE), np.full(4, 6.0))
    det = detector().detect(finish(image, rng))
    assert det.ok, det.detail
    assert np.max(np.abs(match(det.points_px, np.array(SQUARE)))) < 0.2


def test_wrong_image_size_is_bad_image():
    det = detector().detect(np.zeros((480, 640), np.uint8))
    assert det.reason is RejectReason.BAD_IMAGE
    assert "640x480" in det.detail


def test_dark_blobs():
    rng = np.random.default_rng(5)
    image = np.full((486, 648), 200.0, np.float32) + rng.normal(0, 3, (486, 648)).astype(np.float32)
    draw_discs(image, np.array(SQUARE), np.full(4, 7.0), level=30.0)
    image = finish(image, rng, 2.0, 0.7)
    assert detector().detect(image).reason is not None  # bright polarity finds nothing
    det = detector(polarity="dark").detect(image)
    assert det.ok, det.detail
    assert np.max(np.abs(match(det.points_px, np.array(SQUARE)))) < 0.1


def test_colour_range():
    grey = _scene(SQUARE, [7.0] * 4, level=90.0)  # discs no brighter than the ground...
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    mask = np.zeros(grey.shape, np.uint8)
    for c, r in SQUARE:
        cv2.circle(mask, (int(c), int(r)), 7, 255, -1)
    bgr[mask > 0] = (0, 0, 220)  # ...but red
    det = detector(polarity="color", hsv_low=(0, 120, 80), hsv_high=(10, 255, 255)).detect(bgr)
    assert det.ok, det.detail
    assert np.max(np.abs(match(det.points_px, np.array(SQUARE)))) < 0.6


def test_region_of_interest_tracks_and_falls_back():
    det = detector(roi=True)
    trajectory = [
        ((-1.0 + 0.02 * k, -0.6, -3.0 + 0.01 * k), 0.02 * k, 0.0, -0.174) for k in range(6)
    ]
    used = []
    for seed, (pos, roll, pitch, yaw) in enumerate(trajectory):
        image, truth = render_pose(pos, roll, pitch, yaw, seed=seed)
        d = det.detect(image)
        assert d.ok, d.detail
        assert np.max(np.abs(match(d.points_px, truth))) < 0.3
        # Same answer as a fresh full-frame search of the same image.
        full = detector().detect(image)
        np.testing.assert_allclose(
            np.sort(d.points_px, axis=0), np.sort(full.points_px, axis=0), atol=0.05
        )
        used.append(d.used_roi)
    assert used == [False] + [True] * 5
    # A jump far outside the windows: full-frame fallback still finds the target.
    image, truth = render_pose((0.4, 0.3, -2.0), 0.0, 0.0, 0.7, seed=9)
    d = det.detect(image)
    assert d.ok and not d.used_roi
    assert np.max(np.abs(match(d.points_px, truth))) < 0.3


def test_region_of_interest_does_not_hide_a_lost_point():
    det = detector(roi=True)
    assert det.detect(_scene(SQUARE, [6.0] * 4)).ok
    d = det.detect(_scene(SQUARE[:3], [6.0] * 3))
    assert d.reason is RejectReason.TOO_FEW_BLOBS and not d.used_roi


@pytest.mark.parametrize("threshold", [120.0, 180.0])
def test_fixed_threshold(threshold):
    image, truth = render_pose((0.2, 0.1, -2.0), 0.05, 0.0, 0.2, seed=11)
    d = detector(threshold=threshold).detect(image)
    assert d.ok, d.detail
    assert np.max(np.abs(match(d.points_px, truth))) < 0.3


def test_a_lighting_gradient_does_not_pull_the_centres():
    # Ground brightening by 0.3 grey levels per pixel to the right: a centroid weighted by
    # intensity above a constant local background drifts by about 0.05 px toward the bright
    # side here; with the fitted plane the error stays under 0.02 px.
    rng = np.random.default_rng(6)
    cols = np.arange(648, dtype=np.float32)[None, :]
    image = np.repeat(20.0 + 0.3 * cols, 486, axis=0).astype(np.float32)
    centres = np.array(SQUARE) + np.array([0.3, -0.2])
    draw_discs(image, centres, np.full(4, 12.0))
    det = detector().detect(finish(image, rng, 1.0, 0.7))
    assert det.ok, det.detail
    assert np.max(np.abs(match(det.points_px, centres))) < 0.02
