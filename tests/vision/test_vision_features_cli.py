"""``companion features``: one image in, points and s out (last line JSON)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from vision_scenes import render_pose

from companion.vision.features_cli import main

PROFILE = str(Path(__file__).resolve().parents[2] / "config" / "sitl.yaml")


def _run(capsys, argv):
    code = main(argv)
    out = capsys.readouterr()
    return code, out.out.strip().splitlines(), out.err


@pytest.mark.parametrize("binning", [4, 1])
def test_paper_pose_image(tmp_path, capsys, binning):
    roll, pitch = -0.1, 0.06
    image, truth = render_pose((-1.0, -0.6, -3.0), roll, pitch, -0.174, binning=binning, seed=5)
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), image)
    annotated = tmp_path / "annotated.png"
    code, lines, _ = _run(
        capsys,
        [
            "--profile",
            PROFILE,
            str(path),
            "--roll",
            str(roll),
            "--pitch",
            str(pitch),
            "--annotate",
            str(annotated),
        ],
    )
    assert code == 0
    result = json.loads(lines[-1])
    np.testing.assert_allclose(result["s"], (0.881, 0.764, 3.0, 0.174), atol=2e-3)
    pts = np.array(result["points_px"])
    d = np.linalg.norm(pts[:, None] - truth[None], axis=2).min(axis=1)
    assert d.max() < 0.3
    assert result["a_m2"] == pytest.approx(3.2144e-6 / 9, rel=5e-3)
    drawn = cv2.imread(str(annotated))
    assert drawn is not None and drawn.shape[:2] == image.shape
    assert np.any(drawn[:, :, 2].astype(int) - drawn[:, :, 1] > 100)  # red marks drawn


def test_without_the_attitude_s_is_wrong(tmp_path, capsys):
    image, _ = render_pose((-1.0, -0.6, -3.0), -0.1, 0.06, -0.174, seed=5)
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), image)
    code, lines, _ = _run(capsys, ["--profile", PROFILE, str(path)])
    assert code == 0
    assert abs(json.loads(lines[-1])["s"][1] - 0.764) > 0.1


def test_target_not_found(tmp_path, capsys):
    path = tmp_path / "empty.png"
    cv2.imwrite(str(path), np.full((486, 648), 60, np.uint8))
    code, lines, err = _run(capsys, ["--profile", PROFILE, str(path)])
    assert code == 1
    result = json.loads(lines[-1])
    assert result["s"] is None and result["reason"] == "no_contrast"
    assert "target not found" in err


def test_bad_inputs_exit_2(tmp_path, capsys):
    wrong = tmp_path / "wrong.png"
    cv2.imwrite(str(wrong), np.zeros((480, 640), np.uint8))
    code, _, err = _run(capsys, ["--profile", PROFILE, str(wrong)])
    assert code == 2 and "640x480" in err
    code, _, err = _run(capsys, ["--profile", PROFILE, str(tmp_path / "missing.png")])
    assert code == 2 and "cannot read image" in err
    code, _, err = _run(capsys, ["--profile", str(tmp_path / "nope.yaml"), str(wrong)])
    assert code == 2 and "cannot read" in err
    assert main([]) == 2
