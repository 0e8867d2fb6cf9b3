"""The hardware profiles load (pure validation: no serial port or camera needed here), the
SITL's ``desired`` scenario exists, and a taught-pose file is what the vision side uses."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.desired import DesiredConfig, load_taught
from companion.profile import load_profile
from companion.schema import ProfileError
from companion.vision.moments import a_star_from_target
from companion.vision.pipeline import make_feature_model
from sitl.config import load_sitl_config

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config"


@pytest.mark.parametrize(
    ("name", "url", "uri"),
    [
        ("px4-hardware", "serial:///dev/ttyAMA0:921600", "/dev/video0"),
        ("ardupilot-hardware", "serial:///dev/ttyAMA0:921600", "rtsp://"),
    ],
)
def test_hardware_profile_loads_with_the_experiment_tuning(name: str, url: str, uri: str) -> None:
    p = load_profile(CONFIG / f"{name}.yaml")
    assert p.link.url == url
    assert p.vision.source.kind == "video"
    assert p.vision.source.uri is not None and p.vision.source.uri.startswith(uri)
    assert p.control.output.mode == "velocity"
    assert p.supervisor.auto is False  # never arms or takes off by itself
    # docs/model.md section 8, experiment (Parrot Bebop 2).
    assert p.control.weights.q_diag == (200, 200, 200, 2, 10, 10, 10)
    assert p.control.weights.r_diag == (1, 1, 1, 1)
    assert tuple(p.control.bounds.x_max) == (2, 2, 5, 3.14, 0.5, 0.5, 0.5)
    assert tuple(p.control.bounds.u_max) == (2, 2, 2, 0.06)
    assert p.desired.height_m == 1.35
    assert p.control.terminal.mode == "off" and p.control.dual_mode is False
    assert Path(p.control.design_file) == CONFIG / "design" / f"{name}.json"


def test_sitl_has_the_desired_scenario() -> None:
    sc = load_sitl_config(CONFIG / "sitl.yaml").scenarios["desired"]
    assert sc.position_m == (0.0, 0.0, -1.0) and sc.yaw_rad == 0.0 and sc.airborne


def _taught(path: Path, a_star: float, s4: float = 0.0) -> Path:
    path.write_text(yaml.safe_dump({"a_star_m2": a_star, "s_star": [0, 0, 1, s4], "frames": 5}))
    return path


def test_taught_file_replaces_the_geometric_a_star(tmp_path: Path) -> None:
    profile = load_profile(CONFIG / "sitl.yaml")
    geometric = make_feature_model(profile.camera, profile.target, profile.desired)
    assert geometric.a_star_m2 == pytest.approx(
        a_star_from_target(profile.target.points_m, 1.0, 2.8e-3)
    )
    taught = _taught(tmp_path / "taught.yaml", 3.3e-6, s4=0.01)
    model = make_feature_model(
        profile.camera, profile.target, DesiredConfig(taught_file=str(taught))
    )
    assert model.a_star_m2 == 3.3e-6 and model.s4_offset_rad == 0.01


def test_relative_taught_file_is_relative_to_the_profile(tmp_path: Path) -> None:
    doc = yaml.safe_load((CONFIG / "sitl.yaml").read_text())
    doc["desired"] = {"height_m": 1.0, "taught_file": "rig.taught.yaml"}
    doc["control"]["design_file"] = str(CONFIG / "design" / "sitl.json")
    profile_path = tmp_path / "rig.yaml"
    profile_path.write_text(yaml.safe_dump(doc))
    _taught(tmp_path / "rig.taught.yaml", 3.0e-6)
    p = load_profile(profile_path)
    assert Path(p.desired.taught_file) == tmp_path / "rig.taught.yaml"
    assert make_feature_model(p.camera, p.target, p.desired).a_star_m2 == 3.0e-6


def test_taught_file_errors_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ProfileError) as exc:
        load_taught(tmp_path / "missing.yaml")
    assert exc.value.key == "desired.taught_file"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"a_star_m2": -1.0, "s_star": [0, 0, 1, 0], "frames": 3}))
    with pytest.raises(ProfileError, match="a_star_m2"):
        load_taught(bad)
    with pytest.raises(ProfileError, match="at most one"):
        DesiredConfig(a_star_m2=3e-6, taught_file="x.yaml")


def test_teach_statistics_and_steadiness() -> None:
    import numpy as np

    from companion.teach import measure_taught, steadiness_warnings
    from companion.vision.moments import image_moments, project_target

    target = [(0.25, 0.2, 0.0), (-0.25, 0.2, 0.0), (-0.25, -0.2, 0.0), (0.25, -0.2, 0.0)]
    lam = 2.8e-3
    steady = [project_target(target, (0.0, 0.0, -1.0), 0.0, lam) for _ in range(5)]
    m = measure_taught(steady, [(0.0, 0.0)] * 5, lam)
    assert m.a_star_m2 == pytest.approx(3.2144e-6, rel=1e-4) and m.a_std_m2 < 1e-15
    assert m.s_star == pytest.approx((0.0, 0.0, 1.0, 0.0), abs=1e-9)
    assert steadiness_warnings(m) == []
    # Heights 0.9 .. 1.1 m: a changes by about 20 %, and s3 spreads around 1.
    moving = [project_target(target, (0.0, 0.0, -z), 0.0, lam) for z in np.linspace(0.9, 1.1, 5)]
    m = measure_taught(moving, [(0.0, 0.0)] * 5, lam)
    a = [sum(image_moments(p)[2:4]) for p in moving]
    assert m.a_star_m2 == pytest.approx(np.mean(a)) and m.a_std_m2 == pytest.approx(np.std(a))
    assert m.s_star[2] == pytest.approx(1.0, abs=0.01) and m.s_std[2] > 0.03
    assert any("height" in w for w in steadiness_warnings(m))
