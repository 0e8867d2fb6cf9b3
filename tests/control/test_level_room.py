"""Level-room rows (beyond the paper): low starts near the image edge stay in view.

Campaign flight 4 of seed 1 started at 1.93 m with the target 25 px (of 648) from the edge.
The NMPC with the real-image rows alone descended toward z* and tilted to brake, pushing the
target out of the image, and never converged, on the nominal model as in the SITL. The rows
that keep the target inside the image seen at level attitude, with a wider margin, keep room
for that tilt.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.control import closed_loop as cl
from companion.control import visibility as vis
from companion.control.nmpc import RobustNMPC, SolveStatus

# Campaign seed 1, flight 4: s = (0.892, -0.117, 1.934, -0.073), hovering.
LOW_NEAR_EDGE = np.array([0.89193, -0.11684, 1.93377, -0.07272, 0.0, 0.0, 0.0])


def _level(control, margin_px: float):
    vis_cfg = dataclasses.replace(control.visibility, level_margin_px=margin_px)
    return dataclasses.replace(control, visibility=vis_cfg)


def _fly(control, design, x0: np.ndarray) -> cl.ClosedLoopRun:
    nmpc = RobustNMPC(control, design)
    cam = control.visibility.camera
    return cl.simulate(
        nmpc.solve,
        x0,
        steps=100,
        delta_s=control.delta_s,
        z_star=1.0,
        x_max=control.bounds.x_max,
        geometry=vis.image_geometry(cam, 0.0, 0.0),
        sensor_px=cam.sensor_px,
    )


def _converged(run: cl.ClosedLoopRun) -> bool:
    return bool(np.linalg.norm(run.x[-1] - np.array([0, 0, 1, 0, 0, 0, 0])) < 0.05)


def test_the_sitl_profile_has_the_level_rows(profile) -> None:
    control, _ = profile
    assert control.visibility.soft and control.visibility.level_margin_px > 0
    assert control.visibility.level_slack_weight < control.visibility.slack_weight


def test_a_low_start_near_the_edge_stays_in_view_only_with_the_level_rows(profile, design) -> None:
    control, _ = profile
    with_rows = _fly(control, design, LOW_NEAR_EDGE)
    without = _fly(_level(control, 0.0), design, LOW_NEAR_EDGE)
    assert with_rows.worst_px.max() < 0, "a target point left the real image"
    assert _converged(with_rows)
    assert with_rows.max_x_excess <= 0 and not with_rows.used_fallback.any()
    # Without them the same start loses the target for good (> 100 px out, never converges).
    assert without.worst_px.max() > 100
    assert not _converged(without)


def test_the_level_rows_leave_the_paper_start_alone(profile, design) -> None:
    # From the paper's start the level rows never bind: same inputs as without them.
    control, _ = profile
    a = RobustNMPC(dataclasses.replace(control, dual_mode=False), design)
    b = RobustNMPC(_level(dataclasses.replace(control, dual_mode=False), 0.0), design)
    ra, rb = a.solve(cl.PAPER_S0), b.solve(cl.PAPER_S0)
    assert ra.status == rb.status == SolveStatus.SOLVED
    np.testing.assert_allclose(ra.u, rb.u, atol=1e-6)


def test_the_warm_start_shifts_the_level_slacks_with_their_stages(profile, design) -> None:
    control, _ = profile
    nmpc = RobustNMPC(dataclasses.replace(control, dual_mode=False), design)
    lay = nmpc.layout
    assert lay.n_level_slack == lay.n + 1 and lay.nlevel == 4
    res = nmpc.solve(LOW_NEAR_EDGE, t_s=0.0)
    assert res.status == SolveStatus.SOLVED
    level = nmpc._warm_src.res["x"][lay.level_slack_index].copy()
    # The start is inside the 150 px level margin: its row is violated, by about 50 px.
    assert level[0] == pytest.approx(50, abs=10)
    e = nmpc._warm_src.res["x"][lay.vis_slack_index].copy()
    nmpc._shift_warm_start(1)
    np.testing.assert_allclose(nmpc.backend.args["x0"][lay.level_slack_index][:-1], level[1:])
    np.testing.assert_allclose(nmpc.backend.args["x0"][lay.vis_slack_index][:-1], e[1:])
