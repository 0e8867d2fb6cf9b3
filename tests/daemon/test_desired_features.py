"""What the servo converges to: the target's centre, or the taught pose's features."""

from __future__ import annotations

from pathlib import Path

import yaml

from companion.desired import DesiredConfig, desired_features


def test_without_a_taught_pose_the_reference_is_over_the_target_centre():
    assert desired_features(DesiredConfig()) == (0.0, 0.0, 1.0, 0.0)


def test_a_taught_pose_gives_its_s1_s2_with_s3_one_and_s4_zero(tmp_path: Path):
    taught = tmp_path / "taught.yaml"
    doc = {"a_star_m2": 3.3e-6, "s_star": [0.07, -0.04, 1.002, 0.31], "frames": 30}
    taught.write_text(yaml.safe_dump(doc))
    got = desired_features(DesiredConfig(taught_file=str(taught)))
    assert got == (0.07, -0.04, 1.0, 0.0)
