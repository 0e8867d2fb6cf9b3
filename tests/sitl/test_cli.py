"""The sitl command line: bad input names the key and exits 2; a busy port exits 1."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest
from sitl_process import PROFILE, ROOT, free_instance

from sitl.config import SitlConfig, load_sitl_config
from sitl.schema import ProfileError


def run_sitl(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sitl", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_shipped_profile_loads_with_the_papers_numbers():
    cfg = load_sitl_config(PROFILE)
    assert isinstance(cfg, SitlConfig)
    assert cfg.vehicle.mass_kg == 1.2
    assert cfg.vehicle.inertia_kg_m2 == (0.013, 0.013, 0.023)
    paper = cfg.scenarios["paper"]
    assert paper.position_m == (-1.0, -0.6, -3.0) and paper.yaw_rad == -0.174 and paper.airborne
    assert paper.disturbance is not None and paper.disturbance.w_bar == 0.015
    assert cfg.camera.focal_length_m / (
        cfg.camera.pixel_size_m * cfg.camera.binning
    ) == pytest.approx(500)


@pytest.mark.parametrize(
    ("yaml_text", "key"),
    [
        ("sitl: {vehicle: {mass_kg: -1}}", "sitl.vehicle.mass_kg"),
        ("sitl: {vehicle: {mass_kilograms: 1}}", "sitl.vehicle.mass_kilograms"),
        ("sitl: {camera: {binning: two}}", "sitl.camera.binning"),
        ("sitl: {disturbance: {type: hurricane}}", "sitl.disturbance.type"),
        ("sitl: {scenarios: {x: {position_m: [1, 2]}}}", "sitl.scenarios.x.position_m"),
        ("other: 1", "sitl"),
    ],
)
def test_bad_profile_names_the_key(tmp_path: Path, yaml_text: str, key: str):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml_text)
    with pytest.raises(ProfileError) as err:
        load_sitl_config(path)
    assert err.value.key == key
    proc = run_sitl("--profile", str(path))
    assert proc.returncode == 2
    assert f"'{key}'" in proc.stderr


def test_bad_option_values_exit_2():
    assert run_sitl("--profile", str(PROFILE), "--scenario", "nowhere").returncode == 2
    assert run_sitl("--profile", str(PROFILE), "--set", "vehicle.mass_kg=abc").returncode == 2
    assert run_sitl("--profile", str(PROFILE), "--speed", "-3").returncode == 2
    assert run_sitl("--profile", str(PROFILE), "--set", "params.COM_OBL_RC_ACT=99").returncode == 2


def test_busy_port_exits_1_and_says_which():
    n = free_instance()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 14580 + n))
        proc = run_sitl("--profile", str(PROFILE), "--instance", str(n), "--no-camera")
    assert proc.returncode == 1
    assert str(14580 + n) in proc.stderr


def test_duration_runs_and_reports(tmp_path: Path):
    n = free_instance()
    truth = tmp_path / "t.csv"
    proc = run_sitl(
        "--profile",
        str(PROFILE),
        "--instance",
        str(n),
        "--no-camera",
        "--scenario",
        "paper",
        "--speed",
        "inf",
        "--duration",
        "3",
        "--truth-log",
        str(truth),
    )
    assert proc.returncode == 0, proc.stderr
    assert '"event": "stopped"' in proc.stdout
    rows = truth.read_text().splitlines()
    assert len(rows) - 1 == pytest.approx(3 * 50, abs=2)
