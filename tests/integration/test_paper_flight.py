"""The companion flies the paper's scenario in the real SITL, over real UDP, judged by truth.

Thresholds: converged (the companion's claim: inside Omega(eps) for the dwell), and the truth
agrees: final position within 0.10 m and yaw within 0.05 rad of the desired pose (the set
Omega(eps) allows about |s - s*| < 0.1, i.e. 0.1 m at z* = 1 m); every true feature inside
its bound and every true velocity within 0.5 m/s throughout the servo; every command inside U; every
target point inside the image throughout (attitude output; see below for velocity output).
The autopilot flies on, and reports, an estimate with PX4 SIH's errors (``px4_sih``, whatever
the profile's default), as a real PX4 would.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from flightcheck import assert_converged_safely
from flightlib import derived_profile, fly

pytestmark = [pytest.mark.integration, pytest.mark.slow]


# Velocity output: the autopilot's velocity loop adds a tilt of its own to the feed-forward's,
# which the real-image rows (planned through the attitude h implies) do not see; the 60 px
# margin then leaves 1-3 px, sometimes less. 100 px (25 px of the stream) leaves about 13 px.
MARGIN_PX = {"attitude": 60, "velocity": 100}


@pytest.mark.parametrize("mode", ["attitude", "velocity"])
def test_paper_scenario_converges_inside_the_bounds(tmp_path: Path, mode: str):
    profile = derived_profile(
        tmp_path,
        {
            "control.output.mode": mode,
            "control.visibility.margin_px": MARGIN_PX[mode],
            "sitl.estimator.enabled": True,
            "sitl.estimator.preset": "px4_sih",
        },
    )
    res = fly(tmp_path, profile=profile, speed=2.0, timeout_s=120)
    assert not res.hung, res.notes
    assert res.companion_exit == 0
    v = res.verdict
    assert v is not None
    assert v.converged, res.companion
    assert v.final_pose_error_m < 0.10
    assert v.final_yaw_error_rad < 0.05
    assert_converged_safely(res)
    # Between frames the worker prepared the next solve (RobustNMPC.prepare) after nearly
    # every solve (not after the dual mode's local-law steps, which need none).
    c = res.companion
    with (tmp_path / "flight.csv").open() as f:
        solved = sum(row["status"] == "solved" for row in csv.DictReader(f))
    assert solved >= 30 and c["prepared"] >= 0.8 * solved, (solved, c)
    # Every frame's latency splits into its stages (companion/run_stats.py LATENCY_STAGES).
    full = json.loads((tmp_path / "companion_summary.json").read_text())
    lat, stages = full["latency_ms_samples"], full["latency_stage_samples"]
    assert len(lat) >= 30 and all(len(v) == len(lat) for v in stages.values()), stages
    np.testing.assert_allclose(np.sum(list(stages.values()), axis=0), lat, atol=0.02)
    assert np.median(stages["vision"]) > 0 and np.median(stages["solve"]) > 0
