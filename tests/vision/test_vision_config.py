"""Profile sections camera/target/vision: the shipped profile loads, errors name the key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.schema import ProfileError
from companion.vision.config import load_vision_profile

PROFILE = Path(__file__).resolve().parents[2] / "config" / "sitl.yaml"


def test_sitl_profile_loads():
    camera, target, vision, desired = load_vision_profile(PROFILE)
    assert camera.sensor_px == (2592, 1944) and camera.binning == 4
    assert camera.focal_length_px_full == pytest.approx(2000.0)
    assert len(target.points_m) == 4
    assert vision.source.kind == "sitl_udp"
    assert desired.height_m == 1.0


def _write(tmp_path, edit):
    doc = yaml.safe_load(PROFILE.read_text())
    edit(doc)
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["camera"].update(binning=5), "camera.binning"),
        (lambda d: d["camera"].update(focal_length_px=500.0), "camera.pixel_size_m"),
        (lambda d: d["camera"].update(distortion=[0.1, 0.2]), "camera.distortion"),
        (lambda d: d["camera"].pop("focal_length_m"), "camera.focal_length_m"),
        (lambda d: d["target"].update(points_m=[[0, 0, 0]]), "target.points_m"),
        (lambda d: d["vision"]["detector"].update(polarity="grey"), "vision.detector.polarity"),
        (lambda d: d["vision"]["detector"].update(max_area_px=5), "vision.detector.max_area_px"),
        (
            lambda d: d["vision"]["detector"].update(expected_count=3),
            "vision.detector.expected_count",
        ),
        (lambda d: d["vision"]["source"].update(kind="video"), "vision.source.uri"),
        (lambda d: d["vision"]["roi"].update(margin=3), "vision.roi.margin"),
    ],
)
def test_errors_name_the_key(tmp_path, edit, key):
    with pytest.raises(ProfileError) as err:
        load_vision_profile(_write(tmp_path, edit))
    assert err.value.key == key


def test_missing_file_is_a_profile_error(tmp_path):
    with pytest.raises(ProfileError, match="cannot read"):
        load_vision_profile(tmp_path / "nope.yaml")
