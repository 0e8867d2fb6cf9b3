"""``companion plot`` on a recorded flight log (tests/tools/data: the paper scenario in the SITL,
recorded with scripts/fly_paper.py; the truth log is every fifth row of the SITL's)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.plot import (
    context_from_profile,
    desired_image_points,
    point_tracks,
    write_plots,
)
from companion.plot_cli import main as plot_main

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(__file__).resolve().parent / "data"
FLIGHT = DATA / "paper_flight.csv"
TRUTH = DATA / "paper_truth.csv"
PROFILE = ROOT / "config" / "sitl.yaml"
FIGURES = {"image_points", "path_3d", "features", "velocity", "inputs", "attitude"}


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("plots")
    return write_plots(FLIGHT, out, TRUTH, context_from_profile(PROFILE))


def test_every_figure_is_a_sane_png(written) -> None:
    assert {p.path.stem for p in written} == FIGURES
    for p in written:
        size = p.path.stat().st_size
        assert 15_000 < size < 2_000_000, (p.path.name, size)
        image = cv2.imread(str(p.path))
        assert image is not None and image.shape[0] >= 300 and image.shape[1] >= 500
        # Not a blank canvas: a plot has ink on it.
        assert np.count_nonzero(image < 128) > 2000, p.path.name


def test_every_axis_is_labelled(written) -> None:
    for p in written:
        assert p.title
        assert p.labels, p.path.name
        assert all(label.strip() for axis in p.labels for label in axis[1:]), p.labels
        assert p.labels[-1][0].strip(), p.labels  # the (shared) x axis, on the bottom panel


def test_the_demo_draws_the_controller_and_the_judged_velocity_bounds(tmp_path: Path) -> None:
    # The SITL profile plans within 0.45 m/s (0.43 vertically); its flights are judged against
    # the paper's 0.5: velocity.png labels both, the other figures draw one bound unlabelled.
    from plots import demo_context

    written = {p.path.stem: p for p in write_plots(FLIGHT, tmp_path, TRUTH, demo_context())}
    assert written["velocity"].legends == (
        ("controller bound 0.45", "judged bound 0.5"),
        ("controller bound 0.45", "judged bound 0.5"),
        ("controller bound 0.43", "judged bound 0.5"),
    )
    assert all(legend == () for legend in written["inputs"].legends)


def test_path_uses_the_truth_log(written) -> None:
    path = next(p for p in written if p.path.stem == "path_3d")
    assert "ground truth" in path.title


def test_hardware_log_without_positions_says_so(tmp_path: Path) -> None:
    written = write_plots(FLIGHT, tmp_path, None, None)
    path = next(p for p in written if p.path.stem == "path_3d")
    assert "no position" in path.title
    assert len(written) == len(FIGURES)


def test_position_columns_of_the_log_are_used(tmp_path: Path) -> None:
    # A log with the x y z columns the daemon will add (here filled from the truth log).
    with TRUTH.open(newline="") as f:
        truth = list(csv.DictReader(f))
    tt = np.array([float(r["t"]) for r in truth])
    with FLIGHT.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for c in "xyz":
            r[c] = str(np.interp(float(r["t"]), tt, [float(q[c]) for q in truth]))
    log = tmp_path / "flight_xyz.csv"
    with log.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    written = write_plots(log, tmp_path / "out", None, None)
    path = next(p for p in written if p.path.stem == "path_3d")
    assert "LOCAL_POSITION_NED" in path.title


def test_desired_points_are_the_pinhole_projection_at_the_desired_pose() -> None:
    ctx = context_from_profile(PROFILE)
    got = desired_image_points(ctx)
    # docs/model.md section 1: col = cx + u/pixel, u = lambda x/z; binned by 4: f = 500 px.
    f = 2.8e-3 / 1.4e-6 / 4
    cx, cy = (648 - 1) / 2, (486 - 1) / 2
    want = np.array([[cx + f * x / 1.0, cy + f * y / 1.0] for x, y, _ in ctx.target_points_m])
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_tracks_follow_unlabelled_points_through_shuffles() -> None:
    rng = np.random.default_rng(3)
    base = np.array([[100.0, 100.0], [300.0, 100.0], [300.0, 250.0], [100.0, 250.0]])
    frames = []
    for k in range(30):
        pts = base + k * np.array([3.0, -2.0]) + rng.normal(0, 0.5, base.shape)
        frames.append(pts[rng.permutation(4)])
    tracks = point_tracks(frames)
    assert tracks.shape == (30, 4, 2)
    steps = np.linalg.norm(np.diff(tracks, axis=0), axis=2)
    assert steps.max() < 10.0  # no track jumps to another point (they are >= 150 px apart)


def test_cli_writes_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = plot_main(
        [str(FLIGHT), "--out", str(tmp_path), "--truth", str(TRUTH), "--profile", str(PROFILE)]
    )
    assert code == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {Path(p).stem for p in last["plots"]} == FIGURES
    assert all(Path(p).is_file() for p in last["plots"])


def test_cli_refuses_missing_files_and_empty_logs(tmp_path: Path) -> None:
    assert plot_main([str(tmp_path / "nope.csv"), "--out", str(tmp_path)]) == 2
    with FLIGHT.open() as f:
        header = f.readline()
    empty = tmp_path / "never_servoed.csv"
    empty.write_text(header + "1.0,waiting,none" + "," * (header.count(",") - 2) + "\n")
    assert plot_main([str(empty), "--out", str(tmp_path / "o")]) == 1
