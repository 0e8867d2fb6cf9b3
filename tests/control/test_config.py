"""The control: section: the SITL profile loads, the paper's experiment is expressible, and
errors name the dotted key."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from companion.control.config import control_from_mapping, load_control_profile
from companion.schema import ProfileError

PROFILE = Path(__file__).resolve().parents[2] / "config" / "sitl.yaml"


def test_sitl_profile_loads_with_camera_facts_from_the_profile() -> None:
    control, desired = load_control_profile(PROFILE)
    assert control.n_steps == 4
    assert control.bounds.u_max.tolist() == [2.0, 2.0, 2.0, 0.3]
    cam = control.visibility.camera
    assert control.visibility.enabled and cam is not None
    assert cam.focal_px == pytest.approx(2000.0)
    assert cam.sensor_px == (2592, 1944)
    assert len(cam.target_points_m) == 4
    assert Path(control.design_file).is_absolute() and Path(control.design_file).exists()
    assert desired.height_m == 1.0


def test_paper_experiment_is_expressible() -> None:
    doc = {
        "desired": {"height_m": 1.35},
        "control": {
            "design_file": "design/bebop.json",
            "weights": {"q_diag": [200, 200, 200, 2, 10, 10, 10], "r_diag": [1, 1, 1, 1]},
            "bounds": {
                "s_max": [2, 2, 5, 3.14],
                "v_max": [0.5, 0.5, 0.5],
                "h_max": [2, 2, 2],
                "yaw_rate_max": 0.06,
            },
            "terminal": {"mode": "off"},
            "dual_mode": False,
        },
    }
    control, desired = control_from_mapping(doc)
    assert desired.height_m == 1.35
    assert control.terminal.mode == "off" and not control.dual_mode
    assert control.bounds.u_max.tolist() == [2, 2, 2, 0.06]


@pytest.mark.parametrize(
    ("patch", "key"),
    [
        ({"horizon_s": -1.0}, "control.horizon_s"),
        ({"bounds": {"yaw_rate_max": 0}}, "control.bounds.yaw_rate_max"),
        ({"weights": {"q_diag": [1, 2, 3]}}, "control.weights.q_diag"),
        ({"terminal": {"mode": "soft"}}, "control.terminal.mode"),
        ({"solver": {"method": "snopt"}}, "control.solver.method"),
        ({"horizon_s": 0.45}, "control.horizon_s"),
        ({"tuning": 1}, "control.tuning"),
        ({"solver": {"qp_max_iter": 0}}, "control.solver.qp_max_iter"),
        ({"solver": {"rescue": "snopt"}}, "control.solver.rescue"),
        ({"solver": {"cold_start": "ipopt", "rescue": "none"}}, "control.solver.cold_start"),
        (
            {"visibility": {"enabled": True, "margin_px": 60, "slack_weight": 0}},
            "control.visibility.slack_weight",
        ),
        (
            {"visibility": {"enabled": True, "soft": False, "level_margin_px": 150}},
            "control.visibility.level_margin_px",
        ),
    ],
)
def test_errors_name_the_dotted_key(patch: dict, key: str) -> None:
    doc = yaml.safe_load(PROFILE.read_text())
    doc["control"].update(patch)
    with pytest.raises(ProfileError) as err:
        control_from_mapping(doc)
    assert err.value.key == key


def test_visibility_without_camera_section_is_an_error() -> None:
    doc = yaml.safe_load(PROFILE.read_text())
    del doc["camera"]
    with pytest.raises(ProfileError) as err:
        control_from_mapping(doc)
    assert err.value.key == "camera"


def test_soft_visibility_and_the_rescue_are_on_in_the_sitl_profile() -> None:
    control, _ = load_control_profile(PROFILE)
    assert control.visibility.soft and control.visibility.slack_weight > 0
    assert control.solver.rescue == "ipopt"
    # qrqp's per-QP iteration limit follows N unless the profile fixes it.
    assert control.solver.qp_max_iter is None
