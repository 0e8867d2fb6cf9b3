"""``companion design`` writes the file the controller loads and reports honestly."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from companion.control import design as design_mod
from companion.control.config import load_control_profile
from companion.control.design_cli import main

PROFILE = Path(__file__).resolve().parents[2] / "config" / "sitl.yaml"


def test_design_cli_writes_a_loadable_file(tmp_path, capsys) -> None:
    out = tmp_path / "design.json"
    assert main(["--profile", str(PROFILE), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for name in ("12a", "12b", "12c", "15", "eps_bar", "L (P-norm)"):
        assert name in text
    control, desired = load_control_profile(PROFILE)
    d = design_mod.load(out, control, desired.height_m)
    assert d.eps > 0 and d.L_euclidean < d.L
    doc = json.loads(out.read_text())
    assert {"K", "P", "eps", "L", "bounds", "radii", "conditions"} <= doc.keys()


def test_strict_fails_when_a_condition_fails(tmp_path) -> None:
    d = design_mod.design(*[load_control_profile(PROFILE)[0], 1.0])
    rc = main(["--profile", str(PROFILE), "--out", str(tmp_path / "d.json"), "--strict"])
    assert rc == (0 if all(c.holds for c in d.conditions) else 3)


def test_bad_profile_is_exit_code_2(tmp_path, capsys) -> None:
    doc = yaml.safe_load(PROFILE.read_text())
    doc["control"]["w_bar"] = -1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    assert main(["--profile", str(bad), "--out", str(tmp_path / "x.json")]) == 2
    assert "control.w_bar" in capsys.readouterr().err
