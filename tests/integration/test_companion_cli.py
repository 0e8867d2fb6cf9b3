"""The companion command line refuses bad profiles before anything starts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from flightlib import free_instance

ROOT = Path(__file__).resolve().parents[2]


def run_companion(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (("  t_lost_s: 0.5", "  t_lost_s: -1"), "supervisor.t_lost_s"),
        (("  url: udpin://0.0.0.0:14540", "  url: carrier-pigeon://x"), "link.url"),
        (("  horizon_s: 0.4 ", "  horizon_s: 0.45 "), "control.horizon_s"),
        (("servo:", "servo:\n  predict_latncy: true"), "servo.predict_latncy"),
        (("  height_m: 1.0", "  height_m: zero"), "desired.height_m"),
        (("camera: &camera", "gimbal: {}\ncamera: &camera"), "gimbal"),
    ],
)
def test_malformed_profile_exits_2_naming_the_key(tmp_path: Path, edit: tuple[str, str], key: str):
    text = (ROOT / "config" / "sitl.yaml").read_text()
    old, new = edit
    assert old in text
    text = text.replace(old, new, 1).replace(
        "design/sitl.json", str(ROOT / "config/design/sitl.json")
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    proc = run_companion("run", "--profile", str(bad))
    assert proc.returncode == 2, proc.stderr
    assert key in proc.stderr
    assert "Traceback" not in proc.stderr


def test_missing_profile_and_unknown_command():
    assert run_companion("run", "--profile", "/nonexistent.yaml").returncode == 2
    assert run_companion("fly-to-the-moon").returncode == 2
    assert run_companion("--help").returncode == 0


def _profile(tmp_path: Path, **changes: object) -> Path:
    """config/sitl.yaml with its design file made absolute, a 1 s connect timeout (a command
    that starts connecting gives up quickly, exit 1) and dotted ``changes``."""
    doc = yaml.safe_load((ROOT / "config" / "sitl.yaml").read_text())
    doc["control"]["design_file"] = str(ROOT / "config" / "design" / "sitl.json")
    doc["link"]["connect_timeout_s"] = 1.0
    for key, value in changes.items():
        section, leaf = key.split(".")
        doc[section][leaf] = value
    path = tmp_path / "profile.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _command(name: str, tmp_path: Path) -> list[str]:
    """``companion NAME`` with the arguments it needs besides ``--profile``."""
    if name == "features":
        image = tmp_path / "blank.png"
        cv2.imwrite(str(image), np.zeros((486, 648), np.uint8))
        return [name, str(image)]
    if name == "plot":
        return [name, str(ROOT / "tests/tools/data/paper_flight.csv"), "--out", str(tmp_path)]
    if name == "design":
        return [name, "--out", str(tmp_path / "design.json")]
    return [name]


ALL = ("run", "check", "teach", "calibrate-lag", "design", "features", "plot")
# design reads neither the taught pose nor the design file it writes; teach writes the pose.
BAD = {
    "taught_file": ("desired.taught_file", ("run", "check", "calibrate-lag", "features", "plot")),
    "not_yaml": ("<file>", ALL),
    "stale_design": ("control.design_file", ("run", "check", "teach", "calibrate-lag")),
}


def _bad_profile(kind: str, tmp_path: Path) -> Path:
    if kind == "taught_file":
        return _profile(tmp_path, **{"desired.taught_file": "missing.taught.yaml"})
    if kind == "stale_design":
        return _profile(tmp_path, **{"control.w_bar": 0.02})
    path = tmp_path / "broken.yaml"
    path.write_text("camera: [\n")
    return path


@pytest.mark.parametrize(
    ("kind", "command"), [(kind, cmd) for kind, (_, cmds) in BAD.items() for cmd in cmds]
)
def test_every_command_refuses_a_bad_profile_in_one_line(tmp_path: Path, kind: str, command: str):
    proc = run_companion(
        *_command(command, tmp_path), "--profile", str(_bad_profile(kind, tmp_path))
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and BAD[kind][0] in lines[0], proc.stderr


def test_teach_does_not_need_the_taught_file_it_writes(tmp_path: Path):
    profile = _profile(tmp_path, **{"desired.taught_file": "missing.taught.yaml"})
    proc = run_companion(
        "teach", "--profile", str(profile), "--instance", str(free_instance()), "--timeout", "1"
    )
    assert proc.returncode == 1 and "link:" in proc.stderr, proc.stderr  # it went on to connect
