"""Soft real-image rows (issue 5): what the camera sees never makes problem P infeasible.

The rows carry a slack per predicted step with an exact L1 penalty: where the hard rows are
feasible the soft problem has the same solution with zero slack; where they are not (the
target already beyond the window at k = 0, e.g. after late features) it still solves.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.control import closed_loop as cl
from companion.control import visibility as vis
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.model import NU, NX
from companion.control.nmpc import RobustNMPC, SolveStatus, with_solver

U_TOL = 1e-6
# Near the image edge and low: the nearest points sit beyond the column window by more than
# the largest tilt within U (|h| <= 2, about 14 deg) can bring back (about 400 px short).
NEAR_EDGE = np.array([0.95, 0.0, 0.9, 0.0, 0.0, 0.0, 0.0])


def _with_visibility(control, **changes):
    # The level-room rows (their own test file) are off: here the real rows alone are compared.
    changes = {"level_margin_px": 0.0} | changes
    cfg = dataclasses.replace(
        control, visibility=dataclasses.replace(control.visibility, **changes), dual_mode=False
    )
    # One QP solver for both forms: the comparison is about the rows, not about the solver.
    return with_solver(cfg, qpsol="qpoases", backup_qpsol="none", max_iter=50)


@pytest.fixture(scope="module")
def soft_hard(profile, design):
    control, _ = profile
    soft = RobustNMPC(_with_visibility(control, soft=True), design)
    hard = RobustNMPC(_with_visibility(control, soft=False), design)
    return soft, hard


def _worst_row(nmpc: RobustNMPC, xs: np.ndarray, us: np.ndarray) -> float:
    """Largest real-image row of a plan (normalized image units, <= 0: inside the window)."""
    geom = nmpc.problem.geometry
    rows = [vis.aggregated_terms(xs[k], us[k], geom, 1.0, np, 200.0) for k in range(len(us))]
    rows.append(vis.aggregated_terms(xs[-1], us[-1], geom, 1.0, np, 200.0))
    return float(np.max(rows))


def _worst_sent_px(nmpc: RobustNMPC, xs: np.ndarray, us: np.ndarray, d: np.ndarray) -> float:
    """Largest real-image row (px) of a plan flown as the servo sends it, ``u - d``: the
    camera tilts with the attitude of what is sent."""
    return _worst_row(nmpc, xs, us - np.r_[d, 0.0]) * nmpc.problem.geometry.f_px


@pytest.mark.parametrize("d", [(-0.8, 0.0, 0.0), (0.0, -0.8, 0.0)])
def test_in_a_push_the_rows_hold_for_the_attitude_sent(soft_hard, d) -> None:
    """From s(0), where the rows bind, with a disturbance estimate d (m/s^2, V): the servo
    sends u - d, so the vehicle hovers tilted against the push. A plan made without d, flown
    so, puts the target 250-290 px beyond the window; the plan made with d keeps it inside."""
    soft, _ = soft_hard
    d = np.asarray(d)
    soft.reset()
    blind = soft.solve(S0)
    assert _worst_sent_px(soft, blind.x_pred, blind.u_pred, d) > 100
    soft.reset()
    res = soft.solve(S0, u_offset=np.r_[d, 0.0])
    assert res.status == SolveStatus.SOLVED and res.visibility_slack_px <= 1e-6
    assert _worst_sent_px(soft, res.x_pred, res.u_pred, d) <= 1e-3


def test_the_near_edge_state_is_infeasible_with_hard_rows(soft_hard) -> None:
    _, hard = soft_hard
    geom = hard.problem.geometry
    # Premise: even the best tilt within U leaves a point outside the window at k = 0.
    rng = np.random.default_rng(0)
    u_max = hard.u_max
    best = min(
        max(vis.aggregated_terms(NEAR_EDGE, u, geom, 1.0, np, 200.0))
        for u in rng.uniform(-u_max, u_max, (2000, NU))
    )
    assert best > 0.1  # > 200 px beyond the window for every sampled input
    hard.reset()
    res = hard.solve(NEAR_EDGE)
    assert res.used_fallback
    assert res.status in (SolveStatus.INFEASIBLE, SolveStatus.FAILED)


def test_soft_rows_solve_where_hard_rows_are_infeasible(soft_hard) -> None:
    soft, _ = soft_hard
    soft.reset()
    res = soft.solve(NEAR_EDGE)
    assert res.status == SolveStatus.SOLVED and not res.used_fallback
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= soft.u_max + U_TOL)
    np.testing.assert_allclose(res.x_pred[0], NEAR_EDGE)
    # The slack says by how much the camera constraint is missed (px) ...
    worst_px = _worst_row(soft, res.x_pred, res.u_pred) * soft.problem.geometry.f_px
    assert res.visibility_slack_px > 100
    assert res.visibility_slack_px == pytest.approx(worst_px, rel=1e-6, abs=1e-3)
    # ... and the state boxes stay hard: x_1..x_N inside the tightened bounds.
    bounds = soft.design.bounds
    assert np.all(np.abs(res.x_pred[1:]) <= bounds[1:] + U_TOL)


def test_soft_and_hard_rows_agree_where_the_hard_problem_is_feasible(soft_hard) -> None:
    soft, hard = soft_hard
    rng = np.random.default_rng(3)
    states = [S0] + [S0 + rng.uniform(-0.05, 0.05, NX) * (1, 1, 1, 1, 0, 0, 0) for _ in range(4)]
    active = 0
    for x in states:
        soft.reset()
        hard.reset()
        a, b = soft.solve(x), hard.solve(x)
        assert a.status == b.status == SolveStatus.SOLVED
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        np.testing.assert_allclose(a.u_pred, b.u_pred, atol=1e-6)
        assert a.visibility_slack_px <= 1e-6
        active += _worst_row(hard, b.x_pred, b.u_pred) > -1e-6
    # The comparison means something only if the rows bind: from s(0) they do (docs/model.md 9).
    assert active >= 1


def test_the_warm_start_shifts_the_slacks_with_their_stages(soft_hard) -> None:
    soft, _ = soft_hard
    soft.reset()
    soft.solve(NEAR_EDGE, t_s=0.0)
    lay = soft.layout
    e = soft._warm_src.res["x"][lay.vis_slack_index].copy()  # whichever solver produced it
    assert e.shape == (lay.n + 1,) and e[0] > 0
    soft._shift_warm_start(1)
    shifted = soft.backend.args["x0"][lay.vis_slack_index]
    np.testing.assert_allclose(shifted[:-1], e[1:])
    assert shifted[-1] == e[-1]


def test_soft_rows_are_refused_with_hpipm(profile, design) -> None:
    control, _ = profile
    cfg = with_solver(_with_visibility(control, soft=True), qpsol="hpipm")
    with pytest.raises(ValueError, match="hpipm"):
        RobustNMPC(cfg, design)


@pytest.mark.parametrize("visibility", [False, True])
def test_a_measured_state_outside_x_is_solved_not_refused(profile, design, visibility) -> None:
    # The daemon's latency-compensated state may exceed the (tightened) velocity bound by a
    # few cm/s: x_0 is fixed by the measurement, only x_1..x_N are bounded.
    control, _ = profile
    cfg = dataclasses.replace(
        control, visibility=dataclasses.replace(control.visibility, enabled=visibility)
    )
    nmpc = RobustNMPC(cfg, design)
    x = S0.copy()
    x[4:] = [-0.48, -0.47, -0.49]  # toward the target, beyond v_max = 0.45
    assert np.any(np.abs(x) > design.bounds[0])
    res = nmpc.solve(x)
    assert res.status == SolveStatus.SOLVED and not res.used_fallback
    np.testing.assert_allclose(res.x_pred[0], x)
    assert np.all(np.abs(res.x_pred[1:]) <= design.bounds[1:] + U_TOL)
    assert np.all(np.abs(res.u) <= nmpc.u_max + U_TOL)


def test_a_late_start_near_the_edge_recovers_with_soft_rows_and_falls_back_with_hard(
    profile, design
) -> None:
    # Features that arrive late: the vehicle is already moving away, the target near the edge
    # of the window; the hard rows are infeasible at once (docs/model.md section 9).
    control, _ = profile
    x0 = S0 + np.array([0.1, 0.1, 0.0, 0.0, -0.4, -0.4, 0.0])
    geom = vis.image_geometry(control.visibility.camera, 0.0, 0.0)

    def run(soft: bool):
        cfg = dataclasses.replace(
            control,
            visibility=dataclasses.replace(control.visibility, soft=soft, level_margin_px=0.0),
        )
        nmpc = RobustNMPC(cfg, design)
        slack: list[float] = []

        def controller(x, t):
            res = nmpc.solve(x, t)
            slack.append(res.visibility_slack_px)
            return res

        out = cl.simulate(
            controller,
            x0,
            steps=70,
            delta_s=cfg.delta_s,
            z_star=1.0,
            x_max=cfg.bounds.x_max,
            geometry=geom,
            sensor_px=control.visibility.camera.sensor_px,
        )
        return out, np.array(slack)

    hard, _ = run(False)
    assert hard.used_fallback.any()  # the premise: what used to hold and abort the flight
    soft, slack = run(True)
    assert not soft.used_fallback.any()
    assert slack[0] > 10  # the camera constraint was missed at first, and said so ...
    assert np.all(slack[10:] <= 1e-6)  # ... then met again
    # The boxes bind at the samples; between them the yaw rate turns the velocity by ~1e-5.
    # The hard rows' fallbacks leave the box (by 0.06; by 0.1 and more before the braking
    # envelope flew the states outside it back in).
    assert soft.max_x_excess <= 1e-4 and hard.max_x_excess > 0.01
    assert np.all(np.abs(soft.u) <= control.bounds.u_max + U_TOL)
    assert np.linalg.norm(soft.x[-1] - np.array([0, 0, 1, 0, 0, 0, 0])) < 0.05
