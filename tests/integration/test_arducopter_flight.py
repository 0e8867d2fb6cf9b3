"""The companion flies the paper's scenario against the SITL's ArduCopter personality.

Same judge and thresholds as tests/integration/test_paper_flight.py; the link picks ArduCopter
from the HEARTBEAT (``link.autopilot: auto``), flies attitude output in GUIDED_NOGPS with
GUID_OPTIONS bit 3 set on connect, and hands back in LOITER.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from flightcheck import assert_converged_safely
from flightlib import derived_profile, fly

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_paper_scenario_converges_against_arducopter(tmp_path: Path):
    # link.autopilot is "auto" in the profile already; said again so the test does not rely on it
    profile = derived_profile(
        tmp_path, {"link.autopilot": "auto", "control.output.mode": "attitude"}
    )
    res = fly(
        tmp_path,
        profile=profile,
        speed=2.0,
        timeout_s=120,
        sitl_args=("--autopilot", "ardupilot"),
    )
    assert not res.hung, res.notes
    assert res.companion_exit == 0, res.companion
    assert res.sitl is not None
    # The SITL refused nothing the companion sent while servoing in GUIDED_NOGPS.
    dropped = res.sitl.get("dropped", {})
    assert dropped.get("rejected SET_ATTITUDE_TARGET", 0) < 40, dropped  # priming, pre-mode
    v = res.verdict
    assert v is not None
    assert v.converged, res.companion
    assert v.final_pose_error_m < 0.10
    assert v.final_yaw_error_rad < 0.05
    assert_converged_safely(res, in_view=True)
