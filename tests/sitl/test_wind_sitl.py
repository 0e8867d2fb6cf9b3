"""The real SITL process in a wind: ``--set`` overrides reach the physics, the truth log carries
the wind and the drag, and the autopilot's hold keeps the vehicle in place tilted into it."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sitl_process import PROFILE, ROOT, free_instance

from sitl.cli import load_config
from sitl.truthlog import COLUMNS, read_truth_log

WIND_COLUMNS = ("wind_n", "wind_e", "wind_d", "fwx", "fwy", "fwz")


def run_sitl(truth: Path, *args: str, seconds: float = 20.0) -> dict[str, np.ndarray]:
    """Fly the `desired` scenario (hovering at (0, 0, -1)) on the truth: the estimator's errors
    (sitl.estimator) would move the held pose by decimetres, which is not the wind's doing."""
    proc = subprocess.run(
        [
            sys.executable, "-m", "sitl", "--profile", str(PROFILE),
            "--instance", str(free_instance()), "--no-camera", "--scenario", "desired",
            "--speed", "inf", "--duration", str(seconds), "--truth-log", str(truth),
            "--set", "estimator.enabled=false", *args,
        ],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return {k: np.asarray(v) for k, v in read_truth_log(truth).items()}


def test_new_columns_come_last_so_readers_by_name_keep_working() -> None:
    assert COLUMNS[-6:] == WIND_COLUMNS
    # the older columns keep their places
    assert COLUMNS.index("frame_number") == 26
    assert COLUMNS[17:20] == ("wx", "wy", "wz")


def test_set_overrides_reach_the_wind_sections() -> None:
    cfg = load_config(
        PROFILE,
        [
            "wind.steady_m_s=[3, 0, 0]",
            "wind.turbulence=moderate",
            "scenarios.paper.wind.gust_amplitude_m_s=[0, 2, 0]",
            "scenarios.paper.wind.gust_start_s=4",
            "scenarios.paper.wind.gust_length_m=10",
            "vehicle.drag_cd_area_m2=[0.1, 0.1, 0.2]",
        ],
    )
    assert cfg.wind.steady_m_s == (3.0, 0.0, 0.0) and cfg.wind.turbulence == "moderate"
    paper = cfg.scenarios["paper"].wind
    assert paper is not None and paper.gust_length_m == 10.0 and paper.gust_start_s == 4.0
    assert cfg.scenarios["desired"].wind is None  # the sitl: section's wind applies there
    assert cfg.vehicle.drag_cd_area_m2 == (0.1, 0.1, 0.2)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("wind.turbulence=hurricane", "sitl.wind.turbulence"),
        ("wind.speed_m_s=3", "sitl.wind.speed_m_s"),
        ("scenarios.paper.wind.gust_amplitude_m_s=[1, 0, 0]", "sitl.scenarios.paper.wind"),
        ("vehicle.drag_cd_area_m2=[0, -1, 0]", "sitl.vehicle.drag_cd_area_m2"),
    ],
)
def test_bad_wind_keys_exit_2_naming_the_key(override: str, key: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sitl", "--profile", str(PROFILE), "--set", override],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert f"'{key}" in proc.stderr


def test_a_hover_in_a_steady_wind_starts_trimmed_and_holds_its_pose(tmp_path: Path) -> None:
    """5 m/s of air moving east: the airborne start has been flying in it (leaning west, its
    hold's integrator holding the drag), so AUTO_LOITER keeps the pose from the first step
    (started level it was blown 0.1 m east first); the log has the wind and the drag."""
    log = run_sitl(tmp_path / "truth.csv", "--set", "wind.steady_m_s=[0, 5, 0]")
    late = log["t"] > 15.0
    assert np.all(log["wind_e"] == 5.0) and np.all(log["wind_n"] == 0.0)
    assert np.all(log["wind_d"] == 0.0)
    drag = (0.05 * 5.0 + 0.5 * 1.225 * 0.04 * 25.0) / 1.2  # 0.72 m/s^2, the vehicle at rest
    assert log["fwy"][late] == pytest.approx(drag, rel=0.03)
    assert np.abs(log["fwx"][late]).max() < 0.01
    # the scenario's pose is (0, 0, -1), held from the start
    assert np.abs(log["y"]).max() < 0.02 and np.abs(log["x"]).max() < 0.01
    assert np.abs(log["z"] + 1.0).max() < 0.02
    # leaning west from the start: roll left (negative) by atan(drag / g); wx wy wz (the
    # disturbance) stay 0
    assert log["roll"][0] == pytest.approx(-math.atan2(drag, 9.8), rel=0.05)
    assert log["roll"][late] == pytest.approx(-math.atan2(drag, 9.8), rel=0.05)
    assert np.all(log["wx"] == 0.0)


def test_a_hover_in_a_constant_disturbance_starts_trimmed_too(tmp_path: Path) -> None:
    """A constant acceleration disturbance is a steady push as the wind's drag is."""
    log = run_sitl(
        tmp_path / "truth.csv",
        "--set",
        "scenarios.desired.disturbance={type: constant, constant_m_s2: [0.5, 0, 0]}",
        seconds=5.0,
    )
    assert np.abs(log["x"]).max() < 0.02 and np.abs(log["z"] + 1.0).max() < 0.02
    assert log["pitch"][0] == pytest.approx(math.atan2(0.5, 9.8), rel=0.05)  # nose up


def test_calm_air_logs_zero_wind_and_the_drag_of_the_vehicles_own_motion(
    tmp_path: Path,
) -> None:
    log = run_sitl(tmp_path / "truth.csv", seconds=3.0)
    assert all(np.all(log[c] == 0.0) for c in WIND_COLUMNS[:3])
    assert np.abs(log["fwx"]).max() < 1e-3  # hovering at rest: (almost) no drag
