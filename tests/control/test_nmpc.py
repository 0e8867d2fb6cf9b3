"""Robust NMPC in closed loop on the numpy model (no SITL), fallback and failure paths."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.control import closed_loop as cl
from companion.control import design as design_mod
from companion.control.closed_loop import PAPER_S0 as S0
from companion.control.model import NU, X_REF
from companion.control.nmpc import (
    INTERIOR_LAM,
    MAX_STATE,
    RobustNMPC,
    SolveStatus,
    with_solver,
)

STEPS = 70  # 7 s: the paper's start converges in about 5 s
U_TOL = 1e-9


def _p_norm(design, x):
    e = x - X_REF
    return float(np.sqrt(e @ design.P @ e))


def test_first_solve_returns_everything(paper_nmpc) -> None:
    paper_nmpc.reset()
    res = paper_nmpc.solve(S0, t_s=0.0)
    n = paper_nmpc.layout.n
    assert res.status == SolveStatus.SOLVED and not res.used_fallback
    assert res.u.shape == (NU,) and res.x_pred.shape == (n + 1, 7) and res.u_pred.shape == (n, 4)
    np.testing.assert_allclose(res.x_pred[0], S0)
    assert res.iterations > 0 and 0 < res.solve_time_s < 1.0
    # The terminal set cannot be reached from s(0) in T = 0.4 s (docs/model.md section 9).
    assert not res.in_terminal_set and not res.hard_terminal_ok


def test_nominal_closed_loop_reaches_the_ultimate_bound(paper_nmpc, paper_config, design) -> None:
    paper_nmpc.reset()
    run = cl.simulate(
        paper_nmpc.solve,
        S0,
        steps=STEPS,
        delta_s=paper_config.delta_s,
        z_star=1.0,
        x_max=paper_config.bounds.x_max,
    )
    assert _p_norm(design, run.x[0]) > 10 * design.eps_bar
    assert _p_norm(design, run.x[-1]) <= design.eps_bar
    assert run.max_x_excess <= 0
    assert not run.used_fallback.any()
    assert SolveStatus.DUAL_MODE in run.statuses  # Algorithm 1 switched to u = K x^


@pytest.mark.parametrize("kind", ["random", "adversarial"])
def test_disturbed_closed_loop_stays_in_x_and_u(paper_nmpc, paper_config, design, kind) -> None:
    u_max = paper_config.bounds.u_max
    x_max = paper_config.bounds.x_max
    scale = np.sqrt(np.diag(np.linalg.inv(design.P)))
    worst_x, worst_u, finals = -np.inf, -np.inf, []
    for seed in range(20):
        if kind == "random":
            dist = cl.random_ball(paper_config.w_bar, seed, hold_s=0.05)
        else:
            dist = cl.adversarial(paper_config.w_bar, x_max, scale, seed=seed)
        paper_nmpc.reset()
        run = cl.simulate(
            paper_nmpc.solve,
            S0,
            steps=STEPS,
            delta_s=paper_config.delta_s,
            z_star=1.0,
            x_max=x_max,
            disturbance=dist,
        )
        worst_x = max(worst_x, run.max_x_excess)
        worst_u = max(worst_u, float(np.max(np.abs(run.u) - u_max)))
        finals.append(_p_norm(design, run.x[-1]))
    assert worst_x <= 0, f"true state left X by {worst_x}"
    assert worst_u <= U_TOL, f"input left U by {worst_u}"
    # Theorem 2's set, reached in finite time despite the disturbance.
    assert max(finals) <= design.eps_bar


def test_fallback_engages_on_an_infeasible_problem_and_the_loop_goes_on(
    paper_config, design
) -> None:
    # The hard terminal constraint is infeasible from s(0) at T = 0.4 s (docs/model.md section 9).
    hard = dataclasses.replace(
        paper_config, terminal=dataclasses.replace(paper_config.terminal, mode="hard")
    )
    nmpc = RobustNMPC(hard, design)
    run = cl.simulate(
        nmpc.solve, S0, steps=5, delta_s=hard.delta_s, z_star=1.0, x_max=hard.bounds.x_max
    )
    assert run.used_fallback.all()
    assert set(run.statuses) <= {SolveStatus.INFEASIBLE, SolveStatus.FAILED}
    assert np.all(np.abs(run.u) <= hard.bounds.u_max + U_TOL)
    # With no previous plan the fallback is K (x - xr) saturated to U.
    res = nmpc.solve(S0)
    np.testing.assert_allclose(res.u, design.feedback(S0, hard.bounds.u_max))
    assert res.fallback == "feedback"


def test_failure_after_a_plan_applies_the_plans_next_input(paper_config, design) -> None:
    nmpc = RobustNMPC(paper_config, design)
    first = nmpc.solve(S0, t_s=0.0)
    nmpc._plan_u = first.u_pred  # a plan from a good solve, then the solver raises
    nmpc._t_prev = 0.0
    for backend in (nmpc.backend, nmpc.backup, nmpc.rescue):
        backend.args["lbg"][0] = 1.0  # lbg > ubg: no solver answers (CasADi's C++ raises)
    res = nmpc.solve(first.x_pred[1], t_s=0.1)
    assert res.used_fallback and res.fallback == "shifted_plan"
    np.testing.assert_allclose(res.u, first.u_pred[1])
    # The plan keeps covering later failures until it runs out, then K x^ takes over.
    res = nmpc.solve(first.x_pred[2], t_s=0.2)
    np.testing.assert_allclose(res.u, first.u_pred[2])
    nmpc.solve(first.x_pred[3], t_s=0.3)
    res = nmpc.solve(first.x_pred[4], t_s=0.4)
    assert res.fallback == "feedback"


def _one_bad(value: float) -> np.ndarray:
    x = S0.copy()
    x[5] = value
    return x


@pytest.mark.parametrize(
    "bad",
    [
        np.full(7, np.nan),
        np.zeros(6),
        np.array([1e300] * 7),
        _one_bad(np.nan),
        _one_bad(-np.inf),
        _one_bad(MAX_STATE * 1.001),
    ],
)
def test_bad_input_never_raises(paper_nmpc, bad) -> None:
    res = paper_nmpc.solve(bad)
    assert res.used_fallback and res.status == SolveStatus.INVALID_INPUT
    assert res.u.shape == (NU,) and np.all(np.isfinite(res.u))


def test_results_keep_their_arrays_when_the_next_solve_runs(paper_nmpc) -> None:
    paper_nmpc.reset()
    first = paper_nmpc.solve(S0, t_s=0.0)
    kept = [first.u.copy(), first.x_pred.copy(), first.u_pred.copy()]
    u_max = paper_nmpc.u_max
    np.testing.assert_allclose(first.u, np.clip(first.u_pred[0], -u_max, u_max))
    second = paper_nmpc.solve(first.x_pred[1] + 0.02, t_s=0.1)
    assert second.status == SolveStatus.SOLVED
    assert not np.allclose(second.x_pred[0], first.x_pred[0])
    for now, then in zip((first.u, first.x_pred, first.u_pred), kept, strict=True):
        np.testing.assert_array_equal(now, then)


def test_dual_mode_inside_omega_applies_the_local_law(paper_nmpc, design, paper_config) -> None:
    x = X_REF.copy()
    x[0] = 0.01
    assert design.in_terminal_set(x)
    res = paper_nmpc.solve(x)
    assert res.status == SolveStatus.DUAL_MODE and res.iterations == 0
    np.testing.assert_allclose(res.u, design.K @ (x - X_REF))
    assert res.x_pred.shape == (paper_config.n_steps + 1, 7)


def test_dual_mode_off_solves_inside_omega(paper_config, design) -> None:
    cfg = dataclasses.replace(paper_config, dual_mode=False)
    nmpc = RobustNMPC(cfg, design)
    x = X_REF.copy()
    x[0] = 0.01
    res = nmpc.solve(x)
    assert res.status == SolveStatus.SOLVED and res.in_terminal_set and res.hard_terminal_ok


@pytest.mark.parametrize("tail", ["hold", "local_law"])
def test_warm_start_is_the_shifted_previous_solution(paper_config, design, tail) -> None:
    paper_nmpc = RobustNMPC(with_solver(paper_config, shift_tail=tail), design)
    first = paper_nmpc.solve(S0, t_s=0.0)
    paper_nmpc._shift_warm_start(1)
    a = paper_nmpc.backend.args
    xs, us = paper_nmpc._readout(a["x0"])[:2]  # x_0: the state it last checked, S0
    # x_0 is the parameter (the next measurement sets it); x_1.. are the shifted plan.
    np.testing.assert_allclose(xs[1:-1], first.x_pred[2:])
    np.testing.assert_allclose(us[:-2], first.u_pred[1:-1])
    # The new last input: the old one held, or the local law at the old x_N (Theorem 1's
    # candidate); x_N is the model's step from the old x_N under it; the slack is reset to it.
    lay, d = paper_nmpc.layout, paper_nmpc.design
    u_last = first.u_pred[-1] if tail == "hold" else d.feedback(first.x_pred[-1], paper_nmpc.u_max)
    np.testing.assert_allclose(us[-1], u_last, atol=1e-12)
    x_n = np.asarray(paper_nmpc.problem.F(first.x_pred[-1], u_last)).ravel()
    np.testing.assert_allclose(xs[-1], x_n, atol=1e-12)
    assert lay.has_slack
    e = x_n - X_REF
    assert a["x0"][lay.slack_index] == pytest.approx(max(0.0, e @ d.P @ e - d.eps**2), abs=1e-12)
    # The multipliers move with their stages; two steps are two shifts.
    map_w, map_g = paper_nmpc._shift_maps_cache
    res = paper_nmpc._warm_src.res
    np.testing.assert_allclose(a["lam_g0"], res["lam_g"][map_g])
    np.testing.assert_allclose(a["lam_x0"], res["lam_x"][map_w])
    once = a["x0"].copy()
    paper_nmpc._shift_warm_start(2)
    twice = a["x0"].copy()
    res["x"][:], saved = once, res["x"].copy()
    paper_nmpc._shift_warm_start(1)
    np.testing.assert_allclose(a["x0"], twice, atol=1e-12)
    res["x"][:] = saved

    # Over a closed loop, warm starts need fewer iterations than cold starts, same inputs.
    def cold(x, t):
        paper_nmpc.reset()
        return paper_nmpc.solve(x, t)

    kw = {"steps": 40, "delta_s": 0.1, "z_star": 1.0, "x_max": paper_nmpc.config.bounds.x_max}
    paper_nmpc.reset()
    warm_run = cl.simulate(paper_nmpc.solve, S0, **kw)
    cold_run = cl.simulate(cold, S0, **kw)
    np.testing.assert_allclose(warm_run.u, cold_run.u, atol=1e-5)
    assert warm_run.iterations.mean() < 0.8 * cold_run.iterations.mean()


def test_ipopt_reference_gives_the_same_input(paper_config, design, paper_nmpc) -> None:
    ref = RobustNMPC(with_solver(paper_config, method="ipopt"), design)
    rng = np.random.default_rng(5)
    paper_nmpc.reset()
    for _ in range(5):
        x = S0 + rng.uniform(-0.05, 0.05, 7) * np.array([1, 1, 1, 1, 0, 0, 0])
        a = paper_nmpc.solve(x)
        b = ref.solve(x)
        assert a.status == b.status == SolveStatus.SOLVED
        np.testing.assert_allclose(a.u, b.u, atol=1e-5)


def test_a_design_for_other_numbers_is_refused(paper_config, design) -> None:
    other = dataclasses.replace(paper_config, w_bar=0.03)
    with pytest.raises(ValueError, match="other profile numbers"):
        RobustNMPC(other, design)
    with pytest.raises(ValueError, match="other profile numbers"):
        RobustNMPC(paper_config, design, z_star=1.35)


def test_the_ipopt_rescue_answers_when_every_sqp_attempt_fails(paper_config, design) -> None:
    # One SQP iteration cannot converge from a cold start at s(0): the primary always fails.
    starved = with_solver(paper_config, max_iter=1, backup_qpsol="none")
    with_rescue = RobustNMPC(starved, design)
    without = RobustNMPC(with_solver(starved, rescue="none"), design)
    ref = RobustNMPC(with_solver(paper_config, method="ipopt"), design)
    b = without.solve(S0)
    assert b.status != SolveStatus.SOLVED
    a = with_rescue.solve(S0)
    assert a.status == SolveStatus.SOLVED and not a.used_fallback and a.solver == "ipopt"
    np.testing.assert_allclose(a.u, ref.solve(S0).u, atol=1e-6)


@pytest.fixture(scope="module")
def n10(paper_config, profile):
    """The paper's problem at N = 10 (interpreted: no compile for one test) and its design."""
    cfg = dataclasses.replace(with_solver(paper_config, jit=False), horizon_s=1.0)
    return cfg, design_mod.design(cfg, profile[1])


def test_a_cold_start_from_n10_goes_to_ipopt_first_and_warms_the_sqp(n10, paper_nmpc) -> None:
    cfg, d = n10
    nmpc = RobustNMPC(cfg, d)
    first = nmpc.solve(S0, 0.0)
    assert first.status == SolveStatus.SOLVED and first.solver == "ipopt"
    # Its interior multipliers were cleaned: none left between 0 and INTERIOR_LAM.
    for key in ("lam_x", "lam_g"):
        lam = np.abs(nmpc.rescue.res[key])
        assert not np.any((lam > 0) & (lam < INTERIOR_LAM))
        assert np.any(lam >= INTERIOR_LAM)  # the active ones stay
    # The next solve, warm from IPOPT's plan, is the SQP's, with the reference's answer.
    x1 = first.x_pred[1]
    second = nmpc.solve(x1, cfg.delta_s)
    assert second.status == SolveStatus.SOLVED and second.solver == nmpc.backend.label
    ref = RobustNMPC(with_solver(cfg, method="ipopt"), d)
    np.testing.assert_allclose(second.u, ref.solve(x1).u, atol=1e-6)
    # cold_start: sqp keeps the old order (the SQP fails from cold here, qpOASES answers).
    sqp_first = RobustNMPC(with_solver(cfg, cold_start="sqp"), d).solve(S0, 0.0)
    assert sqp_first.solver == "sqpmethod/qpoases"
    np.testing.assert_allclose(sqp_first.u, first.u, atol=1e-6)
    # Below N = 10 (auto) a cold start is still the SQP's.
    paper_nmpc.reset()
    assert paper_nmpc.solve(S0).solver == paper_nmpc.backend.label


def test_prepare_warms_the_next_solve_and_keeps_its_answer(paper_config, design) -> None:
    plain = RobustNMPC(paper_config, design)
    prepared = RobustNMPC(paper_config, design)
    iters: dict[str, list[int]] = {"plain": [], "prepared": []}
    outcomes: list[bool] = []

    def controller(x: np.ndarray, t: float):
        ref = plain.solve(x, t)
        res = prepared.solve(x, t)
        # Converged from either guess: the same input.
        np.testing.assert_allclose(res.u, ref.u, atol=1e-6)
        if res.status == SolveStatus.SOLVED:
            iters["plain"].append(ref.iterations)
            iters["prepared"].append(res.iterations)
        if res.x_pred is not None:
            outcomes.append(prepared.prepare(res.x_pred[1], t + 0.1))
        return ref

    cl.simulate(
        controller,
        S0,
        steps=40,
        delta_s=0.1,
        z_star=1.0,
        x_max=paper_config.bounds.x_max,
        disturbance=cl.random_ball(paper_config.w_bar, 3, hold_s=0.05),
    )
    assert sum(outcomes) >= 0.8 * len(iters["prepared"])
    # The prepared solve starts from the solution for a state off by the disturbance only.
    assert np.mean(iters["prepared"]) < 0.9 * np.mean(iters["plain"])


def test_prepare_changes_neither_the_fallback_plan_nor_a_failed_warm_start(
    paper_config, design
) -> None:
    nmpc = RobustNMPC(paper_config, design)
    twin = RobustNMPC(paper_config, design)
    first = nmpc.solve(S0, t_s=0.0)
    twin.solve(S0, t_s=0.0)
    # A prepare that fails (its iterate garbage) leaves the shifted plan as the warm start.
    run = nmpc.backend.run

    def failing() -> tuple[bool, str, int]:
        nmpc.backend.res["x"][:] = np.nan
        nmpc.backend.res["lam_g"][:] = np.nan
        return False, "forced failure", 15

    nmpc.backend.run = failing
    assert not nmpc.prepare(first.x_pred[1], 0.1)
    nmpc.backend.run = run
    x1 = first.x_pred[1] + 0.01
    a, b = nmpc.solve(x1, t_s=0.1), twin.solve(x1, t_s=0.1)
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.u, b.u, atol=1e-12)
    # A prepared warm start is for its instant; the fallback still flies the plan's next input.
    assert nmpc.prepare(a.x_pred[1], 0.2)
    for backend in (nmpc.backend, nmpc.backup, nmpc.rescue):
        backend.args["lbg"][0] = 1.0  # lbg > ubg: no solver answers
    res = nmpc.solve(a.x_pred[1], t_s=0.2)
    assert res.used_fallback and res.fallback == "shifted_plan"
    np.testing.assert_allclose(res.u, a.u_pred[1])


def test_prepare_refuses_what_it_cannot_warm(paper_nmpc, design) -> None:
    paper_nmpc.reset()
    assert not paper_nmpc.prepare(S0, 0.1)  # no plan yet
    first = paper_nmpc.solve(S0, t_s=0.0)
    assert not paper_nmpc.prepare(np.full(7, np.nan), 0.1)
    assert not paper_nmpc.prepare(first.x_pred[1], 5.0)  # beyond the horizon
    inside = X_REF.copy()
    inside[0] = 0.01
    assert design.in_terminal_set(inside)
    assert not paper_nmpc.prepare(inside, 0.1)  # dual mode: the local law's step
    assert paper_nmpc.prepare(first.x_pred[1], 0.1)


def test_building_the_qpoases_solver_prints_nothing_on_stdout() -> None:
    # qpOASES prints a licence banner when a solver's memory is allocated; the companion's
    # stdout carries its summary line (and a tool's JSON), so it must stay silent. A child
    # process: C's stdout is block-buffered into a pipe and flushed only at its exit.
    root = Path(__file__).resolve().parents[2]
    code = (
        "from companion.control import design as d\n"
        "from companion.control.config import load_control_profile\n"
        "from companion.control.nmpc import RobustNMPC\n"
        "c, des = load_control_profile('config/sitl.yaml')\n"
        "assert c.solver.qpsol == 'qpoases'\n"
        "n = RobustNMPC(c, d.load(c.design_file, c, des.height_m), des.height_m, des.yaw_rad)\n"
        "n.solve(n.x_ref)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
