"""Engaged with the target out of view: the companion climbs to look for it (real SITL, UDP)."""

from __future__ import annotations

from pathlib import Path

import pytest
from flightcheck import assert_converged_safely
from flightlib import derived_profile, fly, transition_time

pytestmark = [pytest.mark.integration, pytest.mark.slow]

# Hovering at 1.5 m with the target 0.8 m ahead: its near edge 26 px outside the 648 px image
# (s1 = 0.8, inside X); from 1.8 m up it is wholly in view.
OFFSIDE = {"position_m": [-0.8, 0.0, -1.5], "yaw_rad": 0.0, "airborne": True}


def test_engaged_with_the_target_out_of_view_climbs_finds_it_and_converges(tmp_path: Path):
    profile = derived_profile(tmp_path, {"sitl.scenarios.offside": OFFSIDE})
    # Without the estimator's errors: its baro offset settling lifts the truth before the
    # companion engages, and the target is then in view at once (no search to test).
    # At 1x: from this start (the target half out of view, the image rows infeasible) a cold
    # solve takes 30-55 ms, past the 25 ms a tick has at 2x, and at 2x 1 run in 2 never
    # got a solve in time and held (issue: a starved companion).
    res = fly(
        tmp_path, scenario="offside", profile=profile, speed=1.0,
        sitl_args=("--set", "estimator.enabled=false"),
    )  # fmt: skip
    seq = [tr["to"] for tr in (res.companion or {}).get("transitions", [])]
    assert seq[seq.index("priming") + 1] == "searching", seq
    assert "servoing" in seq and "target_lost" not in seq and "aborting" not in seq
    found = transition_time(res.companion, "servoing")
    search = transition_time(res.companion, "searching")
    # 0.3 m/s from 1.5 m: in view after about 1 s of climb (0.3 m), not at the top (5 s).
    assert found is not None and search is not None and 0.3 < found - search < 3.0
    assert_converged_safely(res)
