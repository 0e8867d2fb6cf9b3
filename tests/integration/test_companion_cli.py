"""The companion command line refuses bad profiles before anything starts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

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
